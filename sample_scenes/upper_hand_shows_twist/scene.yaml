# The inverted-arm motion with the twist in view: the hand turns with the upper arm.
#
# sample_scenes/upper_inverted_arm with the forearm not compensating the twist: while the arm is
# straight its flat hand turns with the upper arm, so the images show the twist throughout.
#
# The right arm repeats sample_scenes/inverted_arm (raised forward and sideways, the elbow opens
# from 100 deg to straight, the upper arm twists by 100 deg while straight, then bends back to
# 100 deg): with the elbow straight the twist is invisible, and the half-turned, backwards-bent
# arm puts elbow and wrist on the same points. The left arm raises forward a little and bends; the
# trunk sways and turns a few degrees. The body is the blended surface of
# tracker/synthetic/soft_body.py (not the tracker's primitives), with sensor noise, a background
# and a light that wanders. Render on demand (not committed):
#   armtrack render sample_scenes/upper_hand_shows_twist/scene.yaml -o results/scenes/upper_hand_shows_twist
# Fields: tracker/synthetic/upper_scene.py (UpperSceneConfig).
kind: upper_body
name: upper_hand_shows_twist
description: Right arm straightens, twists by 100 deg while straight (the hand turns with it), bends again; left arm and trunk move a little.
rig: configs/rigs/default.yaml
n_frames: 40
fps: 20.0
thorax:
  easing: smoothstep
  keyframes:
    - {frame: 0,  position_mm: [0.0, 0.0, 50.0],   yaw_deg: 0.0,  lean_deg: 0.0, side_lean_deg: 0.0}
    - {frame: 20, position_mm: [30.0, 20.0, 45.0], yaw_deg: 6.0,  lean_deg: 4.0, side_lean_deg: -2.0}
    - {frame: 39, position_mm: [10.0, 0.0, 50.0],  yaw_deg: -4.0, lean_deg: 1.0, side_lean_deg: 1.0}
right_arm:
  easing: smoothstep
  keyframes:
    - {frame: 0,  elevation_deg: 70.0, plane_deg: 45.0, twist_deg: -45.0, elbow_flexion_deg: 100.0, pronation_deg: 0.0}
    - {frame: 13, elevation_deg: 76.0, plane_deg: 45.0, twist_deg: -40.0, elbow_flexion_deg: 0.0,   pronation_deg: 20.0}
    - {frame: 25, elevation_deg: 78.0, plane_deg: 45.0, twist_deg: 60.0,  elbow_flexion_deg: 0.0,   pronation_deg: 20.0}
    - {frame: 39, elevation_deg: 72.0, plane_deg: 45.0, twist_deg: 60.0,  elbow_flexion_deg: 100.0, pronation_deg: -10.0}
left_arm:
  easing: smoothstep
  keyframes:
    - {frame: 0,  elevation_deg: 15.0, plane_deg: 70.0, twist_deg: 0.0,  elbow_flexion_deg: 40.0, pronation_deg: 0.0}
    - {frame: 39, elevation_deg: 40.0, plane_deg: 80.0, twist_deg: 10.0, elbow_flexion_deg: 80.0, pronation_deg: 40.0}
noise_sigma: 1.0
blur_sigma: 0.5
seed: 0
background: {enabled: true}
lighting: {direction_jitter_deg: 20.0, intensity_jitter: 0.15, period_frames: 40.0, seed: 0}

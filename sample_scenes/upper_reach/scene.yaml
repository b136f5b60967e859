# Reach forward with one hand, then the other, leaning into each reach.
# Render on demand:  armtrack render sample_scenes/upper_reach/scene.yaml -o results/scenes/upper_reach
# Fields: tracker/synthetic/upper_scene.py (UpperSceneConfig).
kind: upper_body
name: upper_reach
description: Right then left hand reach forward to arm's length and back; the trunk leans and turns into each reach.
rig: configs/rigs/default.yaml
n_frames: 48
fps: 24.0
thorax:
  keyframes:
    - {frame: 0,  position_mm: [0.0, 0.0, 50.0],   yaw_deg: 0.0,  lean_deg: 0.0}
    - {frame: 14, position_mm: [20.0, 40.0, 40.0], yaw_deg: 10.0, lean_deg: 10.0}
    - {frame: 24, position_mm: [0.0, 0.0, 50.0],   yaw_deg: 0.0,  lean_deg: 2.0}
    - {frame: 38, position_mm: [-20.0, 40.0, 40.0], yaw_deg: -10.0, lean_deg: 10.0}
    - {frame: 47, position_mm: [0.0, 0.0, 50.0],   yaw_deg: 0.0,  lean_deg: 0.0}
right_arm:
  keyframes:
    - {frame: 0,  elevation_deg: 15.0, plane_deg: 80.0, twist_deg: 0.0,  elbow_flexion_deg: 100.0, pronation_deg: 0.0}
    - {frame: 14, elevation_deg: 85.0, plane_deg: 80.0, twist_deg: 10.0, elbow_flexion_deg: 10.0,  pronation_deg: 70.0}
    - {frame: 26, elevation_deg: 15.0, plane_deg: 80.0, twist_deg: 0.0,  elbow_flexion_deg: 100.0, pronation_deg: 0.0}
    - {frame: 47, elevation_deg: 20.0, plane_deg: 60.0, twist_deg: 0.0,  elbow_flexion_deg: 80.0,  pronation_deg: -20.0}
left_arm:
  keyframes:
    - {frame: 0,  elevation_deg: 15.0, plane_deg: 80.0, twist_deg: 0.0,  elbow_flexion_deg: 90.0,  pronation_deg: 0.0}
    - {frame: 24, elevation_deg: 20.0, plane_deg: 70.0, twist_deg: 0.0,  elbow_flexion_deg: 100.0, pronation_deg: 10.0}
    - {frame: 38, elevation_deg: 85.0, plane_deg: 80.0, twist_deg: 10.0, elbow_flexion_deg: 10.0,  pronation_deg: 70.0}
    - {frame: 47, elevation_deg: 15.0, plane_deg: 80.0, twist_deg: 0.0,  elbow_flexion_deg: 90.0,  pronation_deg: 0.0}
noise_sigma: 1.0
blur_sigma: 0.5
seed: 1
lighting: {seed: 1}
# A smaller subject than the default body (the tracker estimates the sizes; it never reads these).
body:
  shoulder_offset_mm: [-35.0, -45.0, 165.0]
  upper_arm: {length_mm: 275.0, proximal_radius_mm: 46.0, distal_radius_mm: 35.0}
  forearm: {length_mm: 240.0, proximal_radius_mm: 37.0, distal_radius_mm: 24.0}
  hand: {offset_mm: 74.0, semi_axes_mm: [78.0, 18.0, 41.0]}
  torso:
    chest_centre_mm: [-55.0, -140.0, 0.0]
    chest_semi_axes_mm: [100.0, 160.0, 138.0]
    abdomen_centre_mm: [-50.0, -390.0, 0.0]
    abdomen_semi_axes_mm: [92.0, 175.0, 124.0]
    girdle_half_length_mm: 122.0
    girdle_radius_mm: 46.0

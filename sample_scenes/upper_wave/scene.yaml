# Wave with the right hand (forearm up, the upper arm twisting back and forth) while the left arm
# swings slightly and the trunk turns.
# Render on demand:  armtrack render sample_scenes/upper_wave/scene.yaml -o results/scenes/upper_wave
# Fields: tracker/synthetic/upper_scene.py (UpperSceneConfig).
kind: upper_body
name: upper_wave
description: Right hand waves (upper arm out to the side, twisting), left arm swings, trunk turns.
rig: configs/rigs/default.yaml
n_frames: 45
fps: 30.0
thorax:
  keyframes:
    - {frame: 0,  position_mm: [0.0, 0.0, 50.0],  yaw_deg: -5.0, side_lean_deg: 0.0}
    - {frame: 22, position_mm: [-15.0, 10.0, 50.0], yaw_deg: 8.0, side_lean_deg: -4.0}
    - {frame: 44, position_mm: [0.0, 0.0, 50.0],  yaw_deg: -3.0, side_lean_deg: 0.0}
right_arm:
  keyframes:
    - {frame: 0,  elevation_deg: 20.0, plane_deg: 40.0, twist_deg: 0.0,  elbow_flexion_deg: 60.0,  pronation_deg: 0.0}
    - {frame: 10, elevation_deg: 70.0, plane_deg: 30.0, twist_deg: 80.0, elbow_flexion_deg: 100.0, pronation_deg: -30.0}
    - {frame: 18, elevation_deg: 72.0, plane_deg: 30.0, twist_deg: 50.0, elbow_flexion_deg: 95.0,  pronation_deg: -30.0}
    - {frame: 26, elevation_deg: 72.0, plane_deg: 30.0, twist_deg: 85.0, elbow_flexion_deg: 100.0, pronation_deg: -30.0}
    - {frame: 34, elevation_deg: 72.0, plane_deg: 30.0, twist_deg: 50.0, elbow_flexion_deg: 95.0,  pronation_deg: -30.0}
    - {frame: 44, elevation_deg: 25.0, plane_deg: 40.0, twist_deg: 0.0,  elbow_flexion_deg: 70.0,  pronation_deg: 0.0}
left_arm:
  keyframes:
    - {frame: 0,  elevation_deg: 10.0, plane_deg: 90.0,  twist_deg: 0.0, elbow_flexion_deg: 20.0, pronation_deg: 0.0}
    - {frame: 22, elevation_deg: 25.0, plane_deg: 100.0, twist_deg: 5.0, elbow_flexion_deg: 45.0, pronation_deg: 30.0}
    - {frame: 44, elevation_deg: 10.0, plane_deg: 90.0,  twist_deg: 0.0, elbow_flexion_deg: 20.0, pronation_deg: 0.0}
noise_sigma: 1.0
blur_sigma: 0.5
seed: 2
lighting: {seed: 2}
# A taller subject than the default body (the tracker estimates the sizes; it never reads these).
body:
  shoulder_offset_mm: [-42.0, -55.0, 195.0]
  upper_arm: {length_mm: 330.0, proximal_radius_mm: 53.0, distal_radius_mm: 40.0}
  forearm: {length_mm: 285.0, proximal_radius_mm: 42.0, distal_radius_mm: 27.0}
  hand: {offset_mm: 86.0, semi_axes_mm: [92.0, 21.0, 48.0]}
  torso:
    chest_centre_mm: [-65.0, -160.0, 0.0]
    chest_semi_axes_mm: [118.0, 182.0, 162.0]
    abdomen_centre_mm: [-58.0, -445.0, 0.0]
    abdomen_semi_axes_mm: [106.0, 200.0, 145.0]
    girdle_half_length_mm: 148.0
    girdle_radius_mm: 54.0

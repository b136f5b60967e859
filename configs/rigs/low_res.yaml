# Low-resolution rig: the default rig's 4 cameras (configs/rigs/default.yaml) at 320x240, the same
# poses and field of view (focal lengths and principal points halved): a quarter of the pixels, so
# sparser clouds (tracker/synthetic/prior_suite.py: sparse).
# World frame (see tracker/cameras.py): millimetres, Z up, the subject faces +Y (subject's right = +X),
# origin near the right shoulder joint centre, floor at z = -1400.
# Two stereo pairs, baseline 250 mm, about 2 m from the right arm's workspace (centred near
# (200, 200, -150)): cam0/cam1 stand front-right of the subject (azimuth +35 deg from +Y),
# cam2/cam3 front-left (azimuth -25 deg), 0.35 m above shoulder height, toed in on the same target.
# In each pair the first camera is the left one (on the negative-x side of its partner).
cameras:
  - name: cam0
    fx: 400.0
    fy: 400.0
    cx: 159.5
    cy: 119.5
    distortion: [-0.05, 0.02, 0.0, 0.0, 0.0]
    resolution: [320, 240]
    eye_mm: [1449.5, 1766.6, 350.0]
    target_mm: [200.0, 200.0, -150.0]
    up: [0.0, 0.0, 1.0]
  - name: cam1
    fx: 400.0
    fy: 400.0
    cx: 159.5
    cy: 119.5
    distortion: [-0.05, 0.02, 0.0, 0.0, 0.0]
    resolution: [320, 240]
    eye_mm: [1244.8, 1910.0, 350.0]
    target_mm: [200.0, 200.0, -150.0]
    up: [0.0, 0.0, 1.0]
  - name: cam2
    fx: 400.0
    fy: 400.0
    cx: 159.5
    cy: 119.5
    distortion: [-0.05, 0.02, 0.0, 0.0, 0.0]
    resolution: [320, 240]
    eye_mm: [-531.9, 2065.4, 350.0]
    target_mm: [200.0, 200.0, -150.0]
    up: [0.0, 0.0, 1.0]
  - name: cam3
    fx: 400.0
    fy: 400.0
    cx: 159.5
    cy: 119.5
    distortion: [-0.05, 0.02, 0.0, 0.0, 0.0]
    resolution: [320, 240]
    eye_mm: [-758.5, 1959.8, 350.0]
    target_mm: [200.0, 200.0, -150.0]
    up: [0.0, 0.0, 1.0]
pairs:
  - [cam0, cam1]
  - [cam2, cam3]

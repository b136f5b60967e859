# Two-camera rig: one stereo pair, cam0/cam1 of the default rig (configs/rigs/default.yaml), 640x480.
# World frame (see tracker/cameras.py): millimetres, Z up, the subject faces +Y (subject's right = +X),
# origin near the right shoulder joint centre, floor at z = -1400.
# The pair stands front-right of the subject (azimuth +35 deg from +Y), baseline 250 mm, about 2 m
# from the right arm's workspace (centred near (200, 200, -150)), 0.35 m above shoulder height,
# toed in on that target; cam0 is the left camera (on the negative-x side of cam1). For scenes
# seen from one side only (tracker/synthetic/prior_suite.py: two_cameras).
cameras:
  - name: cam0
    fx: 800.0
    fy: 800.0
    cx: 319.5
    cy: 239.5
    distortion: [-0.05, 0.02, 0.0, 0.0, 0.0]
    resolution: [640, 480]
    eye_mm: [1449.5, 1766.6, 350.0]
    target_mm: [200.0, 200.0, -150.0]
    up: [0.0, 0.0, 1.0]
  - name: cam1
    fx: 800.0
    fy: 800.0
    cx: 319.5
    cy: 239.5
    distortion: [-0.05, 0.02, 0.0, 0.0, 0.0]
    resolution: [640, 480]
    eye_mm: [1244.8, 1910.0, 350.0]
    target_mm: [200.0, 200.0, -150.0]
    up: [0.0, 0.0, 1.0]
pairs:
  - [cam0, cam1]

# The upper body tracked from images alone, with and without joint limits, on the four
# upper-body scenes x two noise seeds (armtrack batch configs/experiments/upper_limits.yaml).
#
# Each scene is rendered (noise, background, a wandering light), turned into background-removed
# body clouds once, and tracked twice: the same config with track.fit.use_limits true / false.
# Sizes are calibrated per run from its first frames. upper_reach is the scene the tracker's
# few chosen settings were looked at on (calibration.prior_weight); report the others.
name: upper_limits
description: Upper-body tracker with and without the learned shoulder field, elbow and pronation ranges.
body: upper
limits: {subject: configs/subjects/default.yaml, seed: 0}
generate:
  motions:
    - sample_scenes/upper_inverted_arm/scene.yaml
    - sample_scenes/upper_hand_shows_twist/scene.yaml
    - sample_scenes/upper_wave/scene.yaml
    - sample_scenes/upper_reach/scene.yaml
  seeds: [0, 1]
base_set: {figures: false}
settings:
  - {name: limits, set: {track.fit.use_limits: true}}
  - {name: no_limits, set: {track.fit.use_limits: false}}

# How strong must the shoulder field alone be to keep the inverted arm right? The shoulder prior
# without the elbow range, at increasing weights, on the bundled inverted-arm scene (and the reach
# motion, to see what a strong prior costs on an ordinary motion).
#   armtrack batch configs/experiments/shoulder_weight.yaml -o results/batch/shoulder_weight
name: shoulder_weight
description: >-
  The shoulder quaternion-field prior alone (no elbow range) at weights 1 to 100, against no
  prior and both priors.
limits:
  subject: configs/subjects/default.yaml
  seed: 0
scenes:
  - {dir: sample_scenes/inverted_arm}
  - {file: sample_scenes/reach/scene.yaml}
base: configs/track/default.yaml
base_set:
  figures: false
settings:
  - {name: none, set: {fit.prior: none}}
  - {name: both, set: {fit.prior: both}}
  - {name: shoulder_w1, set: {fit.prior: shoulder, fit.shoulder_weight: 1.0}}
  - {name: shoulder_w10, set: {fit.prior: shoulder, fit.shoulder_weight: 10.0}}
  - {name: shoulder_w30, set: {fit.prior: shoulder, fit.shoulder_weight: 30.0}}
  - {name: shoulder_w100, set: {fit.prior: shoulder, fit.shoulder_weight: 100.0}}

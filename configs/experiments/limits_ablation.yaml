# The prior ablation behind the README's tracking tables: every bundled motion × four priors.
#   armtrack batch configs/experiments/limits_ablation.yaml -o results/batch/limits_ablation
# The inverted-arm scene is used as rendered (sample_scenes/inverted_arm); the ordinary motions are
# rendered into RUNS/scenes/ on the first run. The joint-limit model is fitted once from the
# default synthetic subject (seed 0), as in `armtrack demo`.
# Format: tracker/experiment.py (keys: name, description, limits, scenes, generate, frames, base,
# base_set, settings, grid).
name: limits_ablation
description: >-
  Does the joint-limit prior help, where and by how much? No limits / elbow range only /
  shoulder quaternion-field prior only / both, on the inverted arm and three ordinary motions.
limits:
  subject: configs/subjects/default.yaml
  seed: 0
scenes:
  - {dir: sample_scenes/inverted_arm}
  - {file: sample_scenes/reach/scene.yaml}
  - {file: sample_scenes/circumduction/scene.yaml}
  - {file: sample_scenes/wave/scene.yaml}
base: configs/track/default.yaml
base_set:
  figures: false
grid:
  fit.prior: [none, elbow, shoulder, both]

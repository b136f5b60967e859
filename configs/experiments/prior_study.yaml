# Which shoulder prior fixes the upper-body tracker's failures, and what does each cost on
# motion that needs no fixing? (armtrack batch configs/experiments/prior_study.yaml -o RUNS)
#
# Fifteen scenes of controlled difficulty from the prior suite (tracker/synthetic/prior_suite.py:
# trap, edge, ordinary, occluded, fast, two_cameras, sparse, noisy at two levels, lost), every true motion inside the
# default synthetic subject's range, so a correct prior never has to fight the truth. Each is
# tracked from images alone with seven settings: the learned guided model fitted on the same
# synthetic subject (guided), the baselines paper / cone / box / nn, the elbow and pronation
# ranges without a shoulder prior (ranges_only), and every prior off (no_limits).
#
# Training and reported scenes, by seed: seed 0 (trap_tw100_el60_s0, ordinary_s0) is the
# training family — a prior's settings (weights, margins) may be chosen on it, one trap to fix
# and one ordinary motion not to spoil; report only seeds 1 and 2 (the other thirteen: traps of
# 60° and 140° of hidden twist, edge, ordinary, occluded, fast, two_cameras, sparse, noisy at 3
# and 6 grey levels, lost; and a third ordinary motion and trap, seed 2, added unseen after a
# fix diagnosed on seed 1). The tags of every scene (summary.csv columns suite.family,
# suite.straight_twist_deg, suite.cameras, …) let the report group the runs by difficulty.
#
# Size: 15 scenes × 7 settings = 105 runs (plus 1 limits fit, 15 renders, 15 cloud sets; 136
# tasks), 36 frames a scene (fast 30). Measured on 2 workers (2 cores): about 15 min.
name: prior_study
description: Shoulder priors (guided, paper, cone, box, nn, ranges only, none) on the prior suite's scenes of controlled difficulty.
body: upper
limits: {subject: configs/subjects/default.yaml, seed: 0}
generate:
  suite:
    # training (seed 0)
    - {family: trap, seeds: [0], params: {straight_twist_deg: [100], elevation_deg: [60]}}
    - {family: ordinary, seeds: [0, 1]}
    # reported (seed 1)
    - {family: trap, seeds: [1], params: {straight_twist_deg: [60, 140], elevation_deg: [60]}}
    # reported (seed 2): added after a failure was diagnosed on ordinary_s1, never looked at
    - {family: ordinary, seeds: [2]}
    - {family: trap, seeds: [2], params: {straight_twist_deg: [100], elevation_deg: [60]}}
    - {family: edge, seeds: [1]}
    - {family: occluded, seeds: [1]}
    - {family: fast, seeds: [1]}
    - {family: two_cameras, seeds: [1]}
    - {family: sparse, seeds: [1]}
    - {family: noisy, seeds: [1], params: {noise_sigma: [3, 6]}}
    - {family: lost, seeds: [1]}
base_set: {figures: false}
settings:
  - {name: guided, set: {prior: given}}
  - {name: paper, set: {prior: paper}}
  - {name: cone, set: {prior: cone}}
  - {name: box, set: {prior: box}}
  - {name: nn, set: {prior: nn}}
  - {name: ranges_only, set: {prior: none}}
  - {name: no_limits, set: {track.fit.use_limits: false}}

# Tracker defaults (tracker.track.TrackConfig): priors on, robust point-to-surface fit,
# Levenberg-Marquardt warm-started from the previous frame. Every field is documented in
# tracker/fit.py (FitConfig) and tracker/track.py (TrackConfig).
fit:
  prior: both            # both | shoulder | elbow | none  (armtrack track --no-limits = none)
  shoulder_weight: 1.0
  elbow_weight: 10.0
  elbow_min_deg: 0.0
  elbow_max_deg: 150.0
  clamp: true            # elbow into its range after each frame (clamp_shoulder: also project the shoulder)
  clamp_shoulder: false
  hand: capsule
  robust: geman_mcclure
  robust_scale_mm: 25.0
  max_points: 1000
  max_iter: 12
  init: auto             # truth of the first frame when the scene has it, else search
figures: true

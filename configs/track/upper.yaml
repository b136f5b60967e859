# Upper-body tracker defaults (armtrack track; tracker/stages/upper_track.py UpperRunConfig).
# Every field is documented where it is defined: track -> tracker/fitting/upper_track.py
# (UpperTrackConfig), track.fit -> tracker/fitting/upper_fit.py (UpperFitConfig), calibration ->
# tracker/fitting/upper_calibrate.py, stereo -> tracker/sensing/stereo_config.py, segment ->
# tracker/sensing/segment.py. Nothing here reads ground truth.
track:
  fit:
    use_limits: true        # armtrack track --no-limits sets false: priors off, all else equal
    shoulder_weight: 1.0
    elbow_weight: 10.0
    pronation_weight: 10.0
    robust: geman_mcclure
    robust_scale_mm: 25.0
  voxel_mm: 25.0
  max_points: 1200
  warm_max_iter: 12
  straight_below_deg: 25.0
  straight_twists_deg: [90.0, -90.0, 180.0]
  lost_distance_mm: 40.0
  lost_fraction: 0.2
calibration:
  enabled: true
  frames: 12
  stride: 2
  rounds: 2
  stature_mm: 1750.0
cache_clouds: true
figures: true

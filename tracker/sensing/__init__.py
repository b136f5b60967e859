"""From cameras to 3-D points: calibrated rigs, stereo matching and fused point clouds."""

# pyomeca / S2M laboratory upper-limb set (e.g. pyomeca's markers_analogs.c3d and markers.trc:
# one instrumented arm, 51 markers, labels like Daphnee:EPICl).
# Approximations:
#   shoulder = ACRO_tip, the acromion tip (the set has no glenohumeral-centre marker)
#   elbow    = midpoint of the lateral / medial epicondyles EPICl, EPICm (as ISB)
#   wrist    = midpoint of the radial / ulnar styloids STYLr, STYLu (as ISB)
#   IJ ~ STER (sternum, at the jugular notch), PX ~ XIPH, C7 ~ T1 (one vertebra lower), T8 ~ T10
# Flat: the recordings instrument a single arm.
shoulder: ACRO_tip
elbow: [EPICl, EPICm]
wrist: [STYLr, STYLu]
IJ: STER
PX: XIPH
C7: T1
T8: T10

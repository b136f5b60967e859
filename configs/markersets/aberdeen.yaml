# Aberdeen (AbdnBiomechEng TechForParalysis) thoracoscapular recordings, e.g. ABD_NL001_FP03.trc:
# one arm and the thorax as lower-case ISB markers in metres, OpenSim axes (Y up); read with
# --units m. The recordings carry a glenohumeral centre of their own (gu), used as is.
#   elbow = midpoint of the lateral / medial epicondyles EpL, EpM (as ISB)
#   wrist = midpoint of the radial / ulnar styloids rs, us (as ISB)
# Flat: the recordings instrument a single arm.
shoulder: gu
elbow: [EpL, EpM]
wrist: [rs, us]
IJ: ij
PX: px
C7: c7
T8: t8

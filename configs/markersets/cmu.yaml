# CMU Graphics Lab motion capture (Vicon Plug-in-Gait-like, 41 markers), e.g. trial 02_05.
# Labels often carry a subject prefix (TakeoMonday:RELB); it is ignored when matching.
# Approximations (the CMU set has no ISB markers):
#   shoulder = RSHO/LSHO, the acromion marker, not the glenohumeral centre (it sits a few cm
#              above and lateral to it and moves with the scapula)
#   elbow    = RELB/LELB, lateral epicondyle only (no medial marker)
#   wrist    = midpoint of the two wrist-bar markers RWRA/RWRB (radial and ulnar side)
#   IJ ~ CLAV (clavicle marker on the jugular notch), PX ~ STRN (sternum, above the xiphoid),
#   C7 = C7, T8 ~ T10 (the lower back marker; the thorax Y axis tilts slightly)
# Hip (the set has no ASIS/PSIS names, and no hip-centre marker):
#   RASIS/LASIS ~ RFWT/LFWT (front waist, over the anterior superior iliac spines)
#   RPSIS/LPSIS ~ RBWT/LBWT (back waist, over the posterior superior iliac spines)
#   the hip centres come from the Harrington et al. (2007) regression on these four
#   knee  = RKNE/LKNE, lateral femoral epicondyle only (the thigh axis leans a few degrees)
#   ankle = RANK/LANK, lateral malleolus only
IJ: CLAV
PX: STRN
C7: C7
T8: T10
RASIS: RFWT
LASIS: LFWT
RPSIS: RBWT
LPSIS: LBWT
right:
  shoulder: RSHO
  elbow: RELB
  wrist: [RWRA, RWRB]
  knee: RKNE
  ankle: RANK
left:
  shoulder: LSHO
  elbow: LELB
  wrist: [LWRA, LWRB]
  knee: LKNE
  ankle: LANK

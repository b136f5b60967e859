# ISB recommendation (Wu et al. 2005, J Biomech 38:981-992) marker names for the shoulder.
#   GH: glenohumeral rotation centre (estimated, e.g. by regression or a functional method)
#   LE / ME: lateral / medial humeral epicondyle  -> the elbow is their midpoint
#   US / RS: ulnar / radial styloid               -> the wrist is their midpoint
#   IJ, PX, C7, T8: thorax (incisura jugularis, processus xiphoideus, spinous processes)
# Hip (Wu et al. 2002, J Biomech 35:543-548), with the Vicon / Plug-in-Gait pelvis labels:
#   RASI / LASI, RPSI / LPSI: right / left anterior and posterior superior iliac spines
#     (the hip joint centres are estimated from them by regression; a recording with hip-centre
#     markers can add RHJC: / LHJC: entries)
#   RFLE / RFME: lateral / medial femoral epicondyle      -> the knee is their midpoint
#   RFAL / RTAM: lateral (fibular) / medial (tibial) malleolus -> the ankle is their midpoint
#   (the leg names of the IOR / CAST protocol, Cappozzo et al. 1995; L... on the left)
# Shoulder: flat, used for either side (one arm per recording). For bilateral recordings copy this file,
# add right:/left: sections with your side-specific labels, and pass it with --markerset.
shoulder: GH
elbow: [LE, ME]
wrist: [US, RS]
IJ: IJ
PX: PX
C7: C7
T8: T8
RASIS: RASI
LASIS: LASI
RPSIS: RPSI
LPSIS: LPSI
right:
  knee: [RFLE, RFME]
  ankle: [RFAL, RTAM]
left:
  knee: [LFLE, LFME]
  ankle: [LFAL, LTAM]

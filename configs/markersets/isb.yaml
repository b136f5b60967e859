# ISB recommendation (Wu et al. 2005, J Biomech 38:981-992) marker names for the shoulder.
#   GH: glenohumeral rotation centre (estimated, e.g. by regression or a functional method)
#   LE / ME: lateral / medial humeral epicondyle  -> the elbow is their midpoint
#   US / RS: ulnar / radial styloid               -> the wrist is their midpoint
#   IJ, PX, C7, T8: thorax (incisura jugularis, processus xiphoideus, spinous processes)
# Flat: used for either side (one arm per recording). For bilateral recordings copy this file,
# add right:/left: sections with your side-specific labels, and pass it with --markerset.
shoulder: GH
elbow: [LE, ME]
wrist: [US, RS]
IJ: IJ
PX: PX
C7: C7
T8: T8

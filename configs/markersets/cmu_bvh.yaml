# CMU motion capture as BVH skeletons (e.g. 131_01.bvh: Hips, LHipJoint -> LeftHip -> LeftKnee ->
# LeftAnkle, RightCollar -> RightShoulder -> RightElbow -> RightWrist). The labels are joint
# names: joint centres of the skeleton, not skin markers. Other CMU conversions name the legs
# LeftUpLeg / LeftLeg / LeftFoot: copy this file, rename, and pass it with --markerset.
# Hip:
#   RHJC / LHJC = RightHip / LeftHip, the hip joint centres (no regression needed)
#   pelvis      = Hips, the root: with both hip centres it spans the pelvis frame (reference
#                 "skeleton": Z from the left to the right hip centre, Y towards the root)
#   knee, ankle = the side's knee and ankle joints
# Shoulder: the joint centres of the arm chain; neck = Chest2 (the upper spine, as the BVH chain
# rule picks it: the shoulder joint's grandparent).
RHJC: RightHip
LHJC: LeftHip
pelvis: Hips
neck: Chest2
right:
  shoulder: RightShoulder
  elbow: RightElbow
  wrist: RightWrist
  knee: RightKnee
  ankle: RightAnkle
left:
  shoulder: LeftShoulder
  elbow: LeftElbow
  wrist: LeftWrist
  knee: LeftKnee
  ankle: LeftAnkle

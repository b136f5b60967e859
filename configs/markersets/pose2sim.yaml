# Pose2Sim / OpenPose-style markerless keypoints (BODY_25 and HALPE_26 names), e.g. the
# Pose2Sim demo TRC files (metres, Y up). Keypoints are joint-centre estimates: the shoulder is
# close to the glenohumeral centre, but there are no thorax markers, so fit in the lab frame
# (neck is the only trunk reference).
neck: Neck
right:
  shoulder: RShoulder
  elbow: RElbow
  wrist: RWrist
left:
  shoulder: LShoulder
  elbow: LElbow
  wrist: LWrist

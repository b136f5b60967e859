"""The articulated arm: body model, kinematics, surface distances, the per-frame fit and
sequence tracking, with the figures of a tracked run."""

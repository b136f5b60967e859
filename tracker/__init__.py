"""armtrack.tracker — synthetic multi-camera scenes, stereo point clouds and the arm tracker.

Builds on :mod:`armtrack.limits` (the joint-limit model enters the fit as a penalty); OpenCV and open3d
are used only at the edges (stereo, point clouds, rendering, I/O).
"""

__all__: list[str] = []

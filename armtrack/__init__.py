"""armtrack — joint limits learned from motion capture, and a stereo tracker that uses them.

The distribution has two libraries and the infrastructure they share:

* :mod:`armtrack.limits` — joint limits for ball-and-socket joints (Herda et al.); standalone:
  it never imports :mod:`armtrack.tracker`, OpenCV or open3d.
* :mod:`armtrack.tracker` — synthetic scenes, stereo point clouds, the articulated fit,
  experiments at scale and the HTTP service.
* :mod:`armtrack.config` (strict YAML configs), :mod:`armtrack.fileio` (atomic writes, the
  JSON writer), :mod:`armtrack.checks` (input checks), :mod:`armtrack.errors` (the project's
  exceptions), :mod:`armtrack.resources` (package data: default configs, the bundled subject).

Importing this package is cheap: nothing heavy (torch, OpenCV, open3d) is imported here.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]

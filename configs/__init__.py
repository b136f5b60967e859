"""Default configs, shipped as package data (``armtrack.configs``) so that a plain install finds
them; :mod:`armtrack.resources` is the one place that looks them up."""

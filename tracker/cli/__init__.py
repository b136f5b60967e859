"""The tracker's command groups of ``armtrack`` (render, stereo, track, demo, batch, serve).

Each module has ``register(app)``; :mod:`armtrack.cli` assembles them with the limits commands.
"""

"""Synthetic multi-camera scenes: scene files and folders, motions, and the renderer.

These stand in for real cameras: the tracker reads only what a scene folder holds (images and
calibration); the truth a render writes is for scoring afterwards.
"""

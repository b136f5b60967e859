"""Experiments at scale: experiment files, the resumable batch runner and its report."""

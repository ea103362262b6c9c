"""Benchmarks of PocketDP3 against the reference network and LeRobot's DiffusionPolicy.

Run each one from the repository root, e.g. ``python -m benchmarks.latency --quick``; see README.md here.
"""

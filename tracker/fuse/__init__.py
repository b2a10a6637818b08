"""Fusion of one frame set: view gating, triangulation methods, the calibration check, the Tracker."""

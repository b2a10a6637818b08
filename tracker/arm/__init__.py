"""The arm: kinematic model (URDF), joint-angle fit, mount calibration."""

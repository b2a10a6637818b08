"""AprilTag detection (full frame and ROI tracking) and the tag bitmaps."""

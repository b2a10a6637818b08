"""Cameras on other computers: `armtrack camera` hosts publish detections over Zenoh, the
fusion node subscribes (see keys.py for the key expressions, encoding.py for the bytes)."""

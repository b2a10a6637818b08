"""The live path: camera workers (threads or processes), sources, the tracking loop, the service."""

"""Time alignment: camera timelines, bringing free-running cameras to common instants, clock offsets."""

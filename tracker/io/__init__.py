"""Files and sinks at the edges: config, scene, rig, poses schema, timestamps, recorder, Rerun."""

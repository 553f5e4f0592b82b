"""Between camera frames: propagate the vision signals with telemetry, and replay over
the camera's latency (:mod:`.relative_pose`)."""

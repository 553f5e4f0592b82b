"""The simulated vehicle, in the order the data flows: ``physics`` (quadrotor (1)-(7),
pan-tilt actuator) → ``world`` (leader, ground markers) → ``camera`` (renderer, sensor, JPEG)
→ ``flight_control`` (PX4-like modes, rate and position loops) → ``telemetry`` (MAVLink
out).  ``vehicle_sim`` is one vehicle with no I/O; ``vehicle_process`` its zenoh/UDP/clock
shell.  Never imports :mod:`vtrack.companion`."""

"""The onboard companion, in the order the data flows: ``vision`` (JPEG frames → R̄, x̄/d*,
n*) → ``estimator`` (propagation between frames, latency replay) → ``control`` (the seed's
(23)-(58) and (83)-(104)) → ``commands`` (SET_ATTITUDE_TARGET and gimbal MAVLink).
The process: ``core`` (the logic, testable in-process), ``missions`` (leader-follow /
track / record), ``command_api`` (the zenoh command table), ``config``
(``CompanionConfig``), ``process`` (zenoh, the clock loops); ``companion`` is the entry
point.  Never imports :mod:`vtrack.vehicle`."""

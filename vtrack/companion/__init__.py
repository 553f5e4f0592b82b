"""The onboard companion, in the order the data flows: ``vision`` (JPEG frames → R̄, x̄/d*,
n*) → ``estimator`` (propagation between frames, latency replay) → ``control`` (the seed's
(23)-(58) and (83)-(104)) → ``commands`` (SET_ATTITUDE_TARGET and gimbal MAVLink).
``companion`` is the process.  Never imports :mod:`vtrack.vehicle`."""

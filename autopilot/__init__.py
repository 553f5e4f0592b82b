"""The onboard companion: vision → estimator → control → commands.

Planned modules (see the open issues): ``vision`` (JPEG frames → R̄, x̄/d*, n*),
``estimator`` (propagation between frames, latency replay), ``control`` (the seed's
(23)-(58) and (77)-(104)), ``commands`` (SET_ATTITUDE_TARGET and gimbal MAVLink)."""

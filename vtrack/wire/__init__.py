"""What every vtrack process needs on the wire: the zenoh key space and session
configuration (:mod:`vtrack.wire.keys`, :mod:`vtrack.wire.session`) and the MAVLink 2 codec
(:mod:`vtrack.wire.mav`)."""

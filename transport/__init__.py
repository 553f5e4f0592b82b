"""What every vtrack process needs on the wire: the zenoh key space and session
configuration (:mod:`transport.keys`, :mod:`transport.session`) and the MAVLink 2 codec
(:mod:`transport.mav`)."""

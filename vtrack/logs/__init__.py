"""Flight logs: the recorder (MCAP + MAVLink tlog, ``recorder``) and the reader
(``reader``).  Scoring and figures built on them live in :mod:`vtrack.ladder`."""

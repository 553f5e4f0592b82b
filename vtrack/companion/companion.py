"""``sitl companion``: the onboard companion process for leader-following and tracking.

Every control period it runs the estimator (vtrack/companion/estimator) and the seed's law
(vtrack/companion/control) on what a real onboard computer sees — camera frames and the
vehicle's MAVLink telemetry over zenoh — and streams SET_ATTITUDE_TARGET (type_mask 128:
ω_n, thrust) and GIMBAL_MANAGER_SET_ATTITUDE (J_c θ̇_c); once the stream has flowed for
``offboard_after_s`` it asks for OFFBOARD, and gives it back for good (until a new
follow/track) when the pilot, a ground-station command or a failsafe takes it away.

In parts:

- :mod:`vtrack.companion.core` — :class:`Companion`: inputs, tick, control period, modes,
  the preemption rule; pure enough to test in-process (no zenoh).
- :mod:`vtrack.companion.missions` — one strategy per mission (leader-follow, track,
  record): reference, vision, d*, law.
- :mod:`vtrack.companion.command_api` — the command table of the zenoh command API
  (records in :mod:`vtrack.wire.records`).
- :mod:`vtrack.companion.process` — the process shell: flags, zenoh, one loop per clock
  mode, the exit summary.
- :mod:`vtrack.companion.config` — :class:`CompanionConfig`, from flags, the scenario's
  ``[companion]`` and ``[run]`` tables.

``record.start`` writes ``flight.mcap`` and ``flight.tlog`` (vtrack/logs/recorder.py) with
every input in the order the companion consumed it, so ``sitl replay`` of a lockstep log
reproduces its commands exactly.
"""

from __future__ import annotations

import sys

from vtrack.companion.config import CompanionConfig
from vtrack.companion.core import Companion
from vtrack.companion.process import build_parser, main

__all__ = ["main", "build_parser", "Companion", "CompanionConfig"]

if __name__ == "__main__":
    sys.exit(main())

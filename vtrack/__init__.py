"""vtrack: a MAVLink SITL flight stack for homography-based (2.5D) visual servoing.

Layers, each importing only those below it (enforced by import-linter, ``.importlinter``):

    cli        the ``sitl`` dispatcher
    gcs        ground station: client, ``gcs`` CLI, ``sitl run``
    ladder     the fidelity ladder: model and vision rungs, scoring, figures, reports, replay
    vehicle ⟂ companion
               vehicle: physics → world → camera → flight_control → telemetry (MAVLink out)
               companion: vision → estimator → control → commands (MAVLink in)
    logs       flight recorder and reader (MCAP + tlog)
    wire       zenoh key space and sessions, MAVLink codec, frame metadata
    config     scenario schema, validation, loading; shipped scenarios (package data)
    geometry   SO(3), pan-tilt kinematics, pinhole camera, relative-pose errors

Conventions (frames, units, notation): docs/CONVENTIONS.md; seed errata: docs/ERRATA.md.
"""

__version__ = "0.2.0"

"""Shared geometry for every vtrack process: SO(3), the pan-tilt kinematics of the seed's
eqs. (8)-(10) and the pinhole camera of eq. (18).  Frames and units: docs/CONVENTIONS.md."""

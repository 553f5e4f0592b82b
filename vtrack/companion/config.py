"""The companion's configuration: one frozen :class:`CompanionConfig`, resolved once.

Sources, strongest first: a ``sitl companion`` flag; the scenario's ``[companion]`` table
(tuning) or ``[run]`` table (rates), so that a by-hand ``sitl companion --scenario X``
flies the rates ``sitl run X`` does; the schema's defaults (vtrack/config/schema.py).
A recorded flight stores the resolved config (:meth:`CompanionConfig.to_record`) and
``sitl replay`` rebuilds it from there (:meth:`CompanionConfig.from_record`).

Times are simulated seconds; rates are Hz.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

__all__ = ["CompanionConfig", "FLAG_FIELDS"]

#: flag dest (``sitl companion --x-y`` → ``x_y``) → config field; the flags a log's
#: ``companion_args`` (logs before the config existed) also carries
FLAG_FIELDS = {
    "control_rate": "control_rate_hz",
    "telemetry_rate": "telemetry_rate_hz",
    "vision_latency": "vision_latency_s",
    "estimator_gain": "estimator_gain",
    "estimator_drift_gain": "estimator_drift_gain",
    "estimator_spread_frames": "estimator_spread_frames",
    "offboard_after": "offboard_after_s",
    "offboard_timeout": "offboard_timeout_s",
    "loss_hold": "loss_hold_s",
    "loss_stop": "loss_stop_s",
}


@dataclass(frozen=True)
class CompanionConfig:
    sysid: int = 1
    control_rate_hz: float = 100.0  # real time: control periods per second (lockstep: per tick)
    telemetry_rate_hz: float = 250.0  # ODOMETRY + gimbal status asked of the vehicle
    vision_latency_s: float = 0.02  # lockstep: exposure → the frame's result is used
    estimator_gain: float = 0.12  # share of each frame's innovation the estimator takes
    estimator_drift_gain: float = 0.0  # leader-motion drift rates (0: leader terms zero)
    estimator_spread_frames: float = 0.0  # a frame's correction spread over N frame periods
    offboard_after_s: float = 1.2  # setpoints streamed before asking for OFFBOARD
    offboard_retry_s: float = 1.0  # between OFFBOARD requests while not granted
    offboard_timeout_s: float = 5.0  # first request → never granted: preempted
    loss_hold_s: float = 1.0  # vision lost this long: hold
    loss_stop_s: float = 3.0  # vision lost this long: stop streaming (vehicle failsafe)

    @classmethod
    def from_scenario(cls, sc, sysid: int = 1, **overrides) -> "CompanionConfig":
        """The scenario's values (``[companion]``, ``[run]`` rates), then ``overrides``
        (config field names; a None value means "not given")."""
        c, r = sc.companion, sc.run
        base = dict(sysid=sysid, control_rate_hz=r.control_rate_hz,
                    telemetry_rate_hz=r.telemetry_rate_hz,
                    vision_latency_s=c.vision_latency_s, estimator_gain=c.estimator_gain,
                    estimator_drift_gain=c.estimator_drift_gain,
                    estimator_spread_frames=c.estimator_spread_frames,
                    offboard_after_s=c.offboard_after_s, offboard_timeout_s=c.offboard_timeout_s,
                    loss_hold_s=c.loss_hold_s, loss_stop_s=c.loss_stop_s)
        base.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**base)

    @classmethod
    def from_args(cls, sc, args) -> "CompanionConfig":
        """From parsed ``sitl companion`` flags (absent flags are None)."""
        return cls.from_scenario(sc, args.sysid, **{
            f: getattr(args, a, None) for a, f in FLAG_FIELDS.items()})

    def to_record(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_record(cls, sc, meta: dict) -> "CompanionConfig":
        """From a log's metadata: ``companion_config`` (this record), or, in older logs,
        ``companion_args`` (the flags, every one resolved to its default then)."""
        import json

        names = {f.name for f in dataclasses.fields(cls)}
        if meta.get("companion_config"):
            d = json.loads(meta["companion_config"])
            return cls(**{k: v for k, v in d.items() if k in names})
        old = json.loads(meta.get("companion_args") or "{}")
        over = {f: old.get(a) for a, f in FLAG_FIELDS.items()}
        return cls.from_scenario(sc, int(old.get("sysid", meta.get("sysid", 1))), **over)

"""The vision rung's sensing, shared by leader-following and trajectory tracking: rendered
frames at the camera rate through the companion's vision, results applied ``latency``
s after exposure, telemetry at ``telemetry_hz`` into the companion's estimator, which
propagates R̄ and x̄_h between frames (vtrack/companion/estimator/relative_pose.py); and the validated reference the vision rung and the
benchmarks servo on (:func:`scenario_leader_reference`)."""

from __future__ import annotations

from vtrack.companion.estimator.relative_pose import RelativePoseEstimator, Telemetry
from vtrack.companion.vision.reference import leader_reference
from vtrack.vehicle.camera.reference import leader_reference_view

__all__ = ["VisionRung", "scenario_leader_reference"]


class VisionRung:
    def __init__(self, d_star: float, camera_rate_hz: float, dt: float, latency: float = 0.02,
                 telemetry_hz: float = 250.0, estimator_gain: float = 0.12,
                 drift_gain: float = 0.0, spread_frames: float = 0.0):
        self.est = RelativePoseEstimator(d_star, gain=estimator_gain, drift_gain=drift_gain,
                                         spread_s=spread_frames / camera_rate_hz)
        self.frame_period, self.next_frame = 1.0 / camera_rate_hz, 0.0
        self.tel_every = max(1, int(round(1.0 / (telemetry_hz * dt))))
        self.latency = latency
        self.pending: list = []  # (t_available, VisionResult)
        self.results: list = []  # every result, in the order applied

    def step(self, k: int, t: float, q, gim, measure):
        """Physics step k at time t: telemetry, a frame when one is due (``measure()``
        returns its VisionResult), due results into the estimator."""
        if k % self.tel_every == 0:
            self.est.on_telemetry(Telemetry(t, q.v.copy(), q.w.copy(), gim.pan, gim.tilt,
                                            gim.pan_rate, gim.tilt_rate))
        if t + 1e-9 >= self.next_frame:
            self.next_frame += self.frame_period
            self.pending.append((t + self.latency, measure()))
        while self.pending and self.pending[0][0] <= t + 1e-9:
            r = self.pending.pop(0)[1]
            self.results.append(r)
            if r.ok:
                self.est.on_measurement(r.t_exposure_s, r.R_bar, r.xbar_h)

    def estimate(self, t: float, default):
        """(R̄, x̄_h) now, or ``default`` before the first measurement."""
        return self.est.estimate(t) if self.est.valid else default


def scenario_leader_reference(sc, scene=None):
    """The companion's validated Reference (p*, n*, d*) of the desired view, with the
    scenario's pattern shape — what the vision rung and the benchmarks servo on."""
    img, K = leader_reference_view(sc, scene)
    L = sc.leader
    return leader_reference(img, K.A, outer=L.pattern_outer_m, inner=L.pattern_inner_m)

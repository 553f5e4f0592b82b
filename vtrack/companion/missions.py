"""What differs between the companion's missions, one strategy per scenario ``mode``.

=============  ==========================  ============================  =====================
mission        reference F* and vision      d* fallback                   law
=============  ==========================  ============================  =====================
leader-follow  the leader's eight features  ``follow.desired_height_m``   (23)-(58), leader_follower
track          ground ArUco markers         −``reference.position_m[2]``  (83)-(104), trajectory_tracker
record         as leader-follow             as leader-follow              none: ``sitl run`` flies it
=============  ==========================  ============================  =====================

**d***, the one rule: the reference's own d* (from its intrinsics file) when it is
positive, else the scenario's, as in the table — the height (m) of the camera above the
feature plane when F* was taken.

A strategy also holds the trajectory tracker's desired sequence and its time origin
(``track_t0``: the sim time the law first ran), so the core stays mission-agnostic.
"""

from __future__ import annotations

from vtrack.wire.records import Event

__all__ = ["Mission", "LeaderFollow", "Track", "Record", "for_scenario"]


class Mission:
    """Base: leader following's vision and reference; no engagement (see subclasses)."""

    engage_cmd: str | None = None  # the command that starts it: "follow" or "track"
    acquired = Event.LEADER_ACQUIRED
    wants_attitude = False  # the law needs R_I^F from ODOMETRY

    def __init__(self, sc):
        self.sc = sc
        self.sequence = None  # a desired sequence (vision/sequence.py), any mission may hold
        self.desired = None  # DesiredTrack: R̄_d(t), x̄_dh(t), the sequence measured against F*
        self.track_t0 = None
        self.est = None  # the companion's RelativePoseEstimator (set with each reference)
        self.ff = None  # the feed-forward's sources (control/ff_sources.py), per session
        self.seen = None  # the last VisionResult that measured (controller.visibility reads it)
        self.visibility_scale = 1.0  # the last factor controller.visibility applied
        self.engage_ramp = None  # reacquire.EngageRamp after a re-acquisition, while it runs
        c = sc.controller
        # the feed-forwards (not in the seed) need the attitude R_I^F from ODOMETRY
        self.wants_attitude = type(self).wants_attitude or c.feedforward != "none" or \
            c.gravity_feedforward

    # ------------------------------------------------------------ reference, vision, d*
    def load_reference(self, image_path: str, intrinsics_path: str):
        from vtrack.companion.vision.reference import load_leader_reference
        L = self.sc.leader
        return load_leader_reference(image_path, intrinsics_path, L.pattern_outer_m,
                                     L.pattern_inner_m)

    def reference_from_image(self, img, A, source: str):
        from vtrack.companion.vision.reference import leader_reference
        L = self.sc.leader
        return leader_reference(img, A, None, L.pattern_outer_m, L.pattern_inner_m, source)

    def make_vision(self, ref):
        from vtrack.companion.vision.pipeline import LeaderVision
        L = self.sc.leader
        return LeaderVision(ref, inner_ratio=L.pattern_inner_m / L.pattern_outer_m)

    def scenario_d_star(self) -> float:
        return float(self.sc.follow.desired_height_m)

    def d_star(self, ref) -> float:
        """The one d* rule (module docstring)."""
        return float(ref.d_star) if ref.d_star and ref.d_star > 0 else self.scenario_d_star()

    @staticmethod
    def features(ref) -> int:
        return int(len(ref.points)) if hasattr(ref, "points") else 4 * len(ref.markers)

    # ------------------------------------------------------------ sequence
    def measure(self, seq, vision):
        """The desired track of ``seq`` measured with ``vision`` (None: not tracked, or no
        F* yet); raises SequenceError.  Pure: may run off the control thread."""
        return None

    def set_sequence(self, seq, vision, desired=None):
        """Hold a desired sequence (measured against F* when this mission tracks one;
        ``desired``: already measured, by :meth:`measure`)."""
        self.sequence = seq

    def on_reference(self, vision, desired=None):
        """F* changed: re-measure what depends on it (``desired``: already measured)."""

    # ------------------------------------------------------------ engagement and law
    def refusal(self, cmd: str, has_ref: bool) -> str | None:
        """Why ``cmd`` (follow/track) cannot start now, or None."""
        return f"scenario {self.sc.name!r} is a recording flight (the ground station flies " \
               "it): nothing to follow"

    def on_engage(self):
        """A follow/track command was accepted: a fresh start."""
        self.track_t0 = None
        self.engage_ramp = None

    def reply_data(self) -> dict:
        return {}

    def law(self, g, t, Rb, xh, v, w, pan, tilt, att):
        """Ū_n of the mission's law; returns (Ū_n, an event to log or None)."""
        raise NotImplementedError

    def law_needs_attitude(self, g) -> bool:
        """Does :meth:`law` read ``att`` now?  (If not, the companion passes None and
        skips making R_I^F from the quaternion: one a control period.)"""
        return True

    def feedforward_state(self, t, pan, tilt, att) -> dict | None:
        """``/companion/state``'s ``feedforward`` block (None: nothing to report)."""
        return None

    def _applied(self, Un):
        """The disturbance observer learns from the thrust sent (clipped as it will be)."""
        if self.ff is not None:
            self.ff.dob.applied(min(0.0, max(-float(self.sc.vehicle.thrust_max_n),
                                             float(Un[0]))))


def _vec(v):
    return None if v is None else [round(float(x), 4) for x in v]


class LeaderFollow(Mission):
    engage_cmd = "follow"
    wants_attitude = True  # /companion/state reports the leader's velocity in I

    def refusal(self, cmd, has_ref):
        if cmd == "track":
            if self.sequence is None:
                return "no desired image sequence loaded (gcs sequence load PATH)"
            return f"scenario {self.sc.name!r} is leader following: use follow"
        if not has_ref:
            return ("no reference image loaded (gcs reference load FILE --intrinsics FILE, "
                    "or gcs reference capture)")
        return None

    def on_engage(self):
        super().on_engage()
        from vtrack.companion.control.ff_sources import LeaderFeedForward
        c = self.sc.controller
        self.ff = LeaderFeedForward(dob_tau=c.disturbance_observer_tau_s) \
            if c.feedforward != "none" or c.disturbance_observer_tau_s > 0 else None

    def law(self, g, t, Rb, xh, v, w, pan, tilt, att):
        from vtrack.companion.control.leader_follower import LFState, control_inputs
        ff = self.ff.step(g, t, self.est, att, pan, tilt, v, w) if self.ff is not None \
            else None
        if self.engage_ramp is not None:  # controller.reacquire.engage_ramp_s (reacquire.py)
            Rb, xh, done = self.engage_ramp.apply(g, t, Rb, xh, v, pan, tilt, ff, att)
            if done:
                self.engage_ramp = None
        Un, *_ = control_inputs(LFState(Rb, xh, v, w, pan, tilt, ff, att), g, False)  # (36'), (57')
        Un = self._visible(Un, Rb, xh, v, pan, tilt, att)
        self._applied(Un)
        return Un, None

    def law_needs_attitude(self, g) -> bool:
        # law() hands att to the feed-forward (and controller.visibility's leader motion
        # through it), the engage ramp and, for gravity feed-forward, control_inputs
        return self.ff is not None or self.engage_ramp is not None or g.gravity_feedforward

    def on_reference(self, vision, desired=None):
        self.A = getattr(getattr(vision, "ref", None), "A", None)
        self.size = getattr(getattr(vision, "ref", None), "size", None)

    def _visible(self, Un, Rb, xh, v, pan, tilt, att=None):
        """controller.visibility (not in the seed, issue 15): ω_n and θ̇_c scaled so the
        last measured features, moved by their predicted image motion, stay in view
        (control/visibility.py); depth from the estimate, x_CL^C = d* x̄_h + R̄ [0,0,d*]."""
        vis = self.sc.controller.visibility
        r = self.seen
        if not vis.enabled or r is None or r.points is None or getattr(self, "A", None) is None:
            return Un
        import numpy as np

        from vtrack.companion.control.visibility import limit_rates
        d = self.est.d_star
        Z = float((d * np.asarray(xh) + np.asarray(Rb) @ np.array([0.0, 0.0, d]))[2])
        A = self.A
        size = self.size or (2 * A[0, 2] + 1, 2 * A[1, 2] + 1)
        v_L_C = None  # controller.visibility.leader_motion (roa10): the leader's own motion
        reserve = vis.leader_speed_max_m_s  # and what of it is not known (no feed-forward: all)
        ff = getattr(self, "ff", None)
        if ff is not None and att is not None and hasattr(ff, "leader_velocity_C"):
            from vtrack.geometry.pantilt import R_F_C
            v_L_C = ff.leader_velocity_C(vis.leader_motion, np.asarray(att) @ R_F_C(pan, tilt))
            reserve = ff.reserve_m_s(vis.leader_motion, vis.leader_speed_max_m_s)
        Un, self.visibility_scale = limit_rates(Un, r.points, np.full(len(r.points), Z),
                                                A[0, 0], (A[0, 2], A[1, 2]), size, pan, tilt,
                                                v, vis.horizon_s, vis.margin_px,
                                                vis.limiter, v_L_C, reserve)
        return Un

    def feedforward_state(self, t, pan, tilt, att):
        """The leader's velocity estimate v̂_L^I (m/s, NED; leader_velocity.py) whenever the
        estimator learns it (``companion.estimator_drift_gain`` > 0), and what is fed."""
        est = self.est
        if est is None or not est.valid or att is None or est.drift_gain <= 0:
            return None
        import numpy as np

        from vtrack.geometry.pantilt import R_F_C
        R_I_C = np.asarray(att) @ R_F_C(pan, tilt)
        d = {"mode": self.sc.controller.feedforward,
             "leader_velocity_m_s": _vec(R_I_C @ (est.d_star * est.x_drift)),
             "leader_rate_rad_s": _vec(R_I_C @ est.w_drift)}
        obs = getattr(getattr(self.ff, "vel", None), "obs", None)
        if obs is not None and obs.est.valid:  # controller.feedforward_velocity_observer
            d.update(leader_velocity_m_s=_vec(R_I_C @ (obs.est.d_star * obs.est.x_drift)),
                     leader_rate_rad_s=_vec(R_I_C @ obs.est.w_drift))
        if self.ff is not None and self.ff.last is not None:
            d.update(weight=round(self.ff.last.weight, 4), fed_velocity_m_s=_vec(self.ff.fed.v),
                     mismatch_m_s=(round(self.ff.vel.mismatch, 4)
                                   if np.isfinite(self.ff.vel.mismatch) else None))
        return d


class Record(LeaderFollow):
    """``record``: the ground station flies the vehicle's position controller (sitl run);
    the companion records, and follows nothing."""

    engage_cmd = None

    def refusal(self, cmd, has_ref):
        return Mission.refusal(self, cmd, has_ref)


class Track(Mission):
    engage_cmd = "track"
    acquired = Event.MARKERS_ACQUIRED
    wants_attitude = True

    def load_reference(self, image_path, intrinsics_path):
        from vtrack.companion.vision.markers import load_marker_reference
        return load_marker_reference(image_path, intrinsics_path)

    def reference_from_image(self, img, A, source):
        from vtrack.companion.vision.markers import marker_reference
        return marker_reference(img, A, source=source)

    def make_vision(self, ref):
        from vtrack.companion.vision.markers import GroundVision
        return GroundVision(ref)

    def scenario_d_star(self):
        return -float(self.sc.reference.position_m[2])

    def measure(self, seq, vision):
        if vision is None or seq is None:
            return None
        from vtrack.companion.vision.sequence import desired_track_cached
        return desired_track_cached(seq, vision)  # a second load reads it (TRACKING.md)

    def set_sequence(self, seq, vision, desired=None):
        """Measured first, so a sequence the vision cannot read changes nothing."""
        if desired is None:
            desired = self.measure(seq, vision)
        if desired is not None:
            self.desired = desired
        self.sequence = seq

    def on_reference(self, vision, desired=None):
        if self.sequence is not None:
            self.desired = desired if desired is not None else \
                self.measure(self.sequence, vision)

    def refusal(self, cmd, has_ref):
        if cmd == "follow":
            return f"scenario {self.sc.name!r} is trajectory tracking: use track"
        if self.sequence is None:
            return "no desired image sequence loaded (gcs sequence load PATH)"
        if not has_ref or self.desired is None:
            return "no reference image loaded (gcs reference load FILE --intrinsics FILE)"
        return None

    def reply_data(self):
        return {"frames": len(self.desired.t_s), "duration_s": self.desired.duration_s}

    def on_engage(self):
        super().on_engage()
        from vtrack.companion.control.ff_sources import TrackFeedForward
        c = self.sc.controller
        self.ff = TrackFeedForward(dob_tau=c.disturbance_observer_tau_s) \
            if c.feedforward != "none" or c.disturbance_observer_tau_s > 0 else None

    def law(self, g, t, Rb, xh, v, w, pan, tilt, att):
        from vtrack.companion.control import trajectory_tracker as tt
        ev = None
        if self.track_t0 is None:
            self.track_t0 = t
            ev = Event.TRACKING_STARTS
        Rd, xd = self.desired.at(t - self.track_t0)
        ff = None
        if self.ff is not None and self.est is not None:
            ff = self.ff.step(g, t - self.track_t0, self.desired, self.est.d_star, Rb, Rd, pan,
                              tilt, att, self.est.age(t), v, w)  # (93'), (103')
        Un, *_ = tt.control_inputs(tt.TTState(Rb, xh, Rd, xd, v, w, pan, tilt, att, ff), g,
                                   False)
        self._applied(Un)
        return Un, ev

    def feedforward_state(self, t, pan, tilt, att):
        """The desired velocity ẋ_IF_d (m/s, NED) from the recorded sequence, and what is fed."""
        if self.ff is None or self.ff.last is None:
            return None
        return {"mode": self.sc.controller.feedforward,
                "desired_velocity_m_s": _vec(self.ff.v_d_I),
                "weight": round(self.ff.last.weight, 4), "fed_velocity_m_s": _vec(self.ff.fed.v)}


def for_scenario(sc) -> Mission:
    return {"track": Track, "record": Record}.get(sc.mode, LeaderFollow)(sc)

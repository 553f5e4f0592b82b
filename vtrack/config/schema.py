"""Scenario files: one TOML file holds everything a flight needs.

The schema is a tree of frozen dataclasses.  Each field's type annotation is its TOML
type, and ``metadata`` carries its range (``ge``/``gt``/``le``/``lt``), its allowed
values (``choices``) or its length (``length``).  :func:`parse` walks the tree and
reports the first problem as a :class:`ScenarioError` naming the key by its dotted path,
e.g. ``vehicle.mass_kg: must be > 0, got -1.0``.  Unknown keys are errors too.

Units are in the key names (``_m``, ``_rad``, ``_hz``...).  Frames: positions are in the
inertial NED frame I unless a key says otherwise (docs/CONVENTIONS.md).
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field

__all__ = ["ScenarioError", "Scenario", "parse", "OFFBOARD_MAX_BODY_RATE_RAD_S"]

# The largest body rate (rad/s, each axis) the vehicle accepts in an offboard
# SET_ATTITUDE_TARGET: the default of its parameter VT_OF_MAX_RATE, and the clip the
# companion applies before sending (vtrack.companion.commands.rates_and_thrust), one number
# for both sides.  The control law's own, tighter limit is controller.body_rate_limit_rad_s.
OFFBOARD_MAX_BODY_RATE_RAD_S = 6.0


class ScenarioError(ValueError):
    """A scenario file is invalid.  ``key`` is the dotted path of the offending key."""

    def __init__(self, key: str, message: str, source: str | None = None):
        self.key = key
        self.message = message
        self.source = source
        where = f"{source}: " if source else ""
        super().__init__(f"{where}{key}: {message}" if key else f"{where}{message}")


def _f(default, **meta):
    """A field with a default and validation metadata."""
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda d=default: type(d)(d), metadata=meta)
    return field(default=default, metadata=meta)


# --------------------------------------------------------------------------- sections


@dataclass(frozen=True)
class Disturbance:
    """N1, N2 disturbances of the seed's (73)-(74): −gain · tanh(·)."""

    force_gain_n: float = _f(0.5, ge=0.0)
    torque_gain_n_m: float = _f(0.5, ge=0.0)


@dataclass(frozen=True)
class Rotors:
    """Rotor map (7) constants."""

    thrust_coefficient_b: float = _f(9.2e-6, gt=0.0)
    arm_length_d_m: float = _f(0.2, gt=0.0)
    drag_coefficient_k: float = _f(1.5e-7, gt=0.0)


@dataclass(frozen=True)
class Vehicle:
    mass_kg: float = _f(0.6, gt=0.0)  # (68)
    inertia_kg_m2: list[float] = _f([0.4, 0.4, 0.6], length=3, gt=0.0)  # diag M, (69)
    gravity_m_s2: float = _f(9.81, ge=0.0)
    thrust_max_n: float = _f(20.0, gt=0.0)
    torque_max_n_m: float = _f(5.0, gt=0.0)
    # down to 250 Hz: PX4's Gazebo-classic and jMAVSim step
    physics_rate_hz: float = _f(1000.0, ge=250.0, le=20000.0)
    # Start pose.  ``initial_position_relative_to = "leader"`` measures the position from
    # the leader pattern's start point (axes of I), "ground" from I's origin.
    initial_position_m: list[float] = _f([0.0, 0.0, -5.0], length=3)
    initial_position_relative_to: str = _f("ground", choices=("ground", "leader"))
    initial_rpy_rad: list[float] = _f([0.0, 0.0, 0.0], length=3)
    disturbance: Disturbance = _f(None)
    rotors: Rotors = _f(None)


@dataclass(frozen=True)
class Gimbal:
    pan_limit_rad: float = _f(1.45, gt=0.0, lt=math.pi / 2)  # Assumption 4
    tilt_limit_rad: float = _f(1.45, gt=0.0, le=math.pi / 2)
    rate_limit_rad_s: float = _f(3.0, gt=0.0)
    initial_pan_rad: float = _f(0.0, gt=-math.pi / 2, lt=math.pi / 2)
    initial_tilt_rad: float = _f(0.0, ge=-math.pi / 2, le=math.pi / 2)


@dataclass(frozen=True)
class Camera:
    """Pinhole camera A of eq. (18) and the sensor model."""

    width_px: int = _f(640, ge=16, le=8192)
    height_px: int = _f(480, ge=16, le=8192)
    focal_px: float = _f(500.0, gt=0.0)
    # Principal point; negative means the image centre ((w − 1)/2, (h − 1)/2).
    cx_px: float = _f(-1.0)
    cy_px: float = _f(-1.0)
    rate_hz: float = _f(30.0, gt=0.0, le=1000.0)
    jpeg_quality: int = _f(90, ge=1, le=100)
    color: bool = _f(False)  # mono by default: 3× cheaper to render, encode, decode
    noise_std_dn: float = _f(2.0, ge=0.0, le=64.0)
    blur_sigma_px: float = _f(0.0, ge=0.0, le=10.0)


@dataclass(frozen=True)
class LeaderPath:
    kind: str = _f("circle", choices=("circle", "line", "figure-eight", "waypoints"))
    center_m: list[float] = _f([0.0, 0.0], length=2)  # circle/eight centre, line start
    radius_m: float = _f(10.0, gt=0.0)  # circle radius; figure-eight half-length
    speed_m_s: float = _f(0.5, ge=0.0)  # circle, line
    start_angle_rad: float = _f(0.0)  # circle
    clockwise: bool = _f(False)  # circle, seen from above
    heading_rad: float = _f(0.0)  # line
    period_s: float = _f(120.0, gt=0.0)  # figure-eight
    waypoints: list[list[float]] = _f([], item_length=3)  # [[t_s, x_m, y_m], ...]
    # waypoints, not in the seed (issue 15, roa11): while stopped the leader turns in place
    # toward its next leg at this rate (rad/s); 0 = it holds the heading it stopped with
    # and takes the next leg's when it sets off (vtrack/vehicle/world/paths.py Waypoints)
    turn_rate_rad_s: float = _f(0.0, ge=0.0, le=10.0)
    start_delay_s: float = _f(0.0, ge=0.0)  # stands still at its start pose until then


@dataclass(frozen=True)
class Leader:
    """The ground robot and its eight coplanar features (seed section 5)."""

    path: LeaderPath = _f(None)
    pattern_outer_m: float = _f(4.0, gt=0.0)  # side of the outer square
    pattern_inner_m: float = _f(2.0, gt=0.0)  # side of the inner square
    plate_margin_m: float = _f(0.4, gt=0.0)  # white border around the outer square
    height_m: float = _f(0.5, gt=0.0)  # top plate (feature plane) above the ground


@dataclass(frozen=True)
class Reacquire:
    """Not in the seed (issue 15; docs/REACQUIRE.md): after the pattern is lost for
    ``companion.loss_hold_s`` the companion searches instead of holding — it predicts where
    the leader went (the estimator's last relative pose and drift velocity), pans/tilts
    the gimbal toward the prediction, levels the body, damps its horizontal velocity and
    climbs up to ``max_climb_m`` to widen the view, and re-engages by itself when the
    pattern is seen again.  Only while the companion still holds OFFBOARD (never re-takes
    it).  vtrack/companion/reacquire.py."""

    enabled: bool = _f(False)
    timeout_s: float = _f(8.0, gt=0.0, le=120.0)  # one search, then give up (stop streaming)
    max_climb_m: float = _f(5.0, ge=0.0, le=50.0)  # climbed at most this per search
    climb_rate_m_s: float = _f(1.0, ge=0.0, le=5.0)
    max_attempts: int = _f(3, ge=1, le=100)  # searches per follow session
    gimbal_gain: float = _f(3.0, gt=0.0, le=50.0)  # 1/s: pan/tilt rate per rad of aim error
    max_tilt_rad: float = _f(0.3, gt=0.0, le=0.8)  # body tilt while damping its velocity
    # settling, once the pattern is seen again: re-engage when within these of the law's
    # pre-loss pose (d* x̄_h,ref, m), the leader's heading (rad) and its predicted velocity
    # (m/s) after at least settle_frames measured frames, or settle_s after the sighting
    settle_position_m: float = _f(0.4, gt=0.0, le=10.0)
    settle_speed_m_s: float = _f(0.25, gt=0.0, le=5.0)
    settle_yaw_rad: float = _f(0.05, gt=0.0, le=3.2)
    settle_frames: int = _f(10, ge=1, le=1000)
    settle_s: float = _f(3.0, gt=0.0, le=60.0)
    # the law's error ramps in over this after re-engaging: it sees its error shifted so
    # that r of (35) is zero at the re-engagement, the shift fading linearly to none
    # (0: the law at once, as printed)
    engage_ramp_s: float = _f(3.0, ge=0.0, le=30.0)
    # the search starts after this long without a measured frame instead of after
    # companion.loss_hold_s (0: loss_hold_s, as before): the law otherwise runs blind on a
    # propagated estimate for loss_hold_s (1 s swung the follower ±1.5 m at ±5 N·m)
    search_after_s: float = _f(0.0, ge=0.0, le=10.0)
    # settle on the law's own errors too (0: off, as before): re-engage only once
    # ‖x̄_h − x̄_h,ref‖ (30) is below settle_xbar_h and ‖e_θ‖ = ‖log R̄‖ (23) below
    # settle_e_theta_rad (or settle_s after the sighting).  The camera's position can be
    # within settle_position_m while x̄_h and R̄ are far apart (a camera turned 0.3 rad with
    # x̄_h making up for it), and the law's coupled x̄_h / e_θ convergence from there
    # swung the body away (SITL figure-eight, roa7).  docs/REACQUIRE.md
    settle_xbar_h: float = _f(0.0, ge=0.0, le=1.0)
    settle_e_theta_rad: float = _f(0.0, ge=0.0, le=3.2)


@dataclass(frozen=True)
class Visibility:
    """Not in the seed (issue 15; docs/REACQUIRE.md): limit ω_n and θ̇_c of (50) so the
    pattern's corners, moved by the predicted image motion over ``horizon_s``, stay
    ``margin_px`` inside the image.  ``limiter``: "project" = the rates closest to the
    law's ask with only the outward image motion of the features at an edge bounded
    (roa9); "scale" = one factor on all of them (roa8: froze a yaw-π turn).
    ``leader_motion`` / ``leader_speed_max_m_s`` (roa10): the leader's estimated velocity in
    the prediction, and the unknown rest of a leader speed bound as a margin reserve.
    vtrack/companion/control/visibility.py."""

    enabled: bool = _f(False)
    horizon_s: float = _f(0.2, gt=0.0, le=2.0)
    margin_px: float = _f(10.0, ge=0.0, le=200.0)
    limiter: str = _f("project", choices=("project", "scale"))
    # roa10: the leader's own predicted image motion in the translation part: "none" =
    # only the follower's velocity (roa9); "fed" = the velocity the feed-forward feeds
    # (slew-limited, faded by its confidence); "estimate" = the estimator's v̂_L
    # unfaded (clipped to the feed-forward's max speed).  Needs controller.feedforward.
    leader_motion: str = _f("none", choices=("none", "fed", "estimate"))
    # roa10: a leader speed bound V (m/s; 0 = off) budgeted as a reserve: the margin line
    # moves inward by f·horizon·V·(1 − c)/Z px, c the feed-forward's confidence in v̂_L
    # (0 without feed-forward or with leader_motion "none")
    leader_speed_max_m_s: float = _f(0.0, ge=0.0, le=5.0)


@dataclass(frozen=True)
class Controller:
    """Gains of the seed's controller: (70)-(72), (75)-(76); Appendix I (113)-(115)."""

    kp: float = _f(20.0, gt=0.0)
    kr: float = _f(10.0, gt=0.0)
    k_eta: float = _f(100.0, gt=0.0)
    eps1: float = _f(1.0, gt=0.0)
    eps2: float = _f(0.1, gt=0.0)
    delta: list[float] = _f([0.1, 0.0, 0.5], length=3)
    zeta1_gain: float = _f(0.1, ge=0.0)  # ζ1 = g ‖v‖_s   (75)
    zeta2_v_gain: float = _f(0.1, ge=0.0)  # ζ2 = g_v ‖v‖ + g_ω ‖ω‖   (76)
    zeta2_w_gain: float = _f(0.1, ge=0.0)
    sigma: float = _f(1e-3, gt=0.0)  # modified norm (56)
    # Per-axis limit on the body-rate command ω_n of (50) (rad/s); 0 = none (the seed's
    # law as printed).  Not in the seed: see autopilot/control/leader_follower.py.
    body_rate_limit_rad_s: float = _f(0.0, ge=0.0)
    # Not in the seed (issue 17): how that limit and the gimbal's rate limit bind: "axis"
    # clips each of ω_n, θ̇_c alone (as before), "vector" scales all five by one factor
    # (the camera turns the way the law asks).  leader_follower.py command_limits.
    rate_limit_shape: str = _f("axis", choices=("axis", "vector"))
    # Trajectory tracker: cancel gravity's known part g R_I^F e3 in U of (103) (attitude
    # from telemetry).  Not in the seed: autopilot/control/trajectory_tracker.py says why.
    gravity_feedforward: bool = _f(False)
    # Not in the seed (issue 15; docs/FEEDFORWARD.md): feed the known terms the law as
    # printed leaves to its robust term.  "none" = the law as printed; "velocity" = the
    # estimated leader velocity (leader-follow) or the recorded desired velocity (track)
    # added to r_p of (36)/(93), and the leader's / desired camera's angular velocity
    # cancelled in U's rotational block; "velocity+delta" also cancels δ's standing offset
    # ‖δ‖ d*/k_p (docs/ERRATA.md E4).  vtrack/companion/control/feedforward.py.
    feedforward: str = _f("none", choices=("none", "velocity", "velocity+delta"))
    # Not in the seed (issue 15): a disturbance observer on (2) estimates N1/m (drag, wind,
    # thrust error) from telemetry v, ω, the attitude and the thrust commanded, with this
    # time constant (s), and cancels it in U's translational block (0 = off: N1 left to
    # the robust term ζ1, as printed).  vtrack/companion/control/feedforward.py dob_step.
    disturbance_observer_tau_s: float = _f(0.0, ge=0.0, le=60.0)
    # Not in the seed (issue 15), leader-following: the law acts on the position error x̄_h
    # scaled down to this norm (dimensionless, × d* in metres; 0 = none, as printed), so a
    # far start is approached at ≤ k_p·limit·d* m/s instead of saturating ω_n and θ̇_c and
    # losing the pattern; it must exceed the law's standing offset (0.074 as printed, ≈ 0
    # with the feed-forward).  vtrack/companion/control/leader_follower.py seen_error.
    position_error_limit: float = _f(0.0, ge=0.0)
    # Not in the seed (issue 15), with position_error_limit > 0: the limit widened by
    # (1 − c)·V/k_p while the leader's velocity is fed at confidence c < 1 (none at all
    # with feedforward = "none": c = 0), V = this (m/s; 0 = off).  The limit bounds the
    # velocity the law asks relative to what it feeds, k_p·L; without the leader's velocity
    # (the pattern just found, the leader starting, stopping or turning: the fade) that
    # capped the follower's own speed at k_p·L = 1 m/s for the defaults and a leader at
    # 0.9 m/s was never caught.  leader_follower.py seen_error.
    position_error_limit_speed_m_s: float = _f(0.0, ge=0.0, le=20.0)
    # Not in the seed (issue 15), with feedforward ≠ "none": the relative speed the frames
    # show and the estimate does not explain (m/s, leader_velocity.py) at which the fed
    # leader velocity starts to fade and is gone ([full, zero]; feedforward.FadeLimits).
    # The defaults fade it through every transient of the follower itself (0.15-0.25 m/s of
    # "mismatch" with v̂_L within 0.05 m/s of the truth, model rung figure-eight), and
    # then the law lags the leader and loses it; [0.2, 0.6] kept it (docs/REACQUIRE.md).
    feedforward_fade_mismatch_m_s: list[float] = _f([0.05, 0.25], length=2)
    # Not in the seed (issue 15), with feedforward ≠ "none": how fast the fed leader velocity
    # may fade out (m/s²) while the frames are fresh (the law acting on each change; once
    # they age, the pattern being lost, it goes at 2 m/s²).  0.5 keeps the law's ω_n ask
    # (k_r/δ3 = 20 s/m) within what 5 N·m gives; 2.0 is the behaviour before, whose fades
    # saturated τ_y after a re-acquisition (docs/FEEDFORWARD.md, feedforward.FadeLimits).
    feedforward_fade_down_m_s2: float = _f(0.5, gt=0.0, le=20.0)
    # Not in the seed (issue 15, roa11), with feedforward ≠ "none": how fast the fed leader
    # velocity may grow (m/s²; feedforward.FadeLimits.accel_up_m_s2, the behaviour before).
    feedforward_fade_up_m_s2: float = _f(0.25, gt=0.0, le=20.0)
    # Not in the seed (issue 15, roa11), leader-following with feedforward ≠ "none": the
    # leader's velocity for the feed-forward from its own observer, a second relative-pose
    # estimator with gains [α, β] (or [α, β, γ]: a constant-acceleration model) fed the
    # same telemetry and frames, instead of the law's estimator's drift rates ([] = those,
    # as before).  leader_velocity.py Observer; docs/FEEDFORWARD.md (roa11).
    feedforward_velocity_observer: list[float] = _f([], ge=0.0)
    # Not in the seed (issue 15, roa11): the mismatch's held peak is released once this many
    # frames in a row agree with the estimate (mismatch below the fade's full end) instead
    # of decaying over 1 s (0 = the hold, as before).  leader_velocity.py.
    feedforward_recovery_frames: int = _f(0, ge=0, le=300)
    # Not in the seed (issue 15, roa12), with feedforward_velocity_observer set: τ > 0 (s)
    # makes the law's relative-pose estimator propagate R̄, x̄_h with the observer's drift
    # rates plus a pull toward the observer's own R̄, x̄_h over τ (a rate, never a step),
    # once the observer has seen 30 frames since (re)acquisition; 0 = its own drift, as
    # before.  Its own (α 0.04, β 0.005) leaves x̄_h ≈ a T² (1 − α)/β ≈ 0.11 m behind a
    # leader ramping at a = 0.5 m/s², which the law does not see (leader_velocity.py
    # drive_drift; docs/REACQUIRE.md, roa12).
    feedforward_observer_drift_s: float = _f(0.0, ge=0.0, le=10.0)
    # Not in the seed (issue 15, roa13), with feedforward_velocity_observer = [α, β, γ]: a
    # known bound A (m/s²) on the leader's acceleration; the observer's acceleration state
    # is clipped to ‖a‖ ≤ A (its angular one to A/d* rad/s²); 0 = unclipped, as before
    # (leader_velocity.clip_accel; docs/FEEDFORWARD.md, roa13).
    leader_accel_max_m_s2: float = _f(0.0, ge=0.0, le=20.0)
    # Not in the seed (issue 15, roa13), with γ: the observer's acceleration state learns
    # only while the feed-forward's confidence c ≥ this (its innovations agree with its
    # estimate), and is dropped otherwise; 0 = always, as before
    # (leader_velocity.accel_gate_open).
    feedforward_accel_gate: float = _f(0.0, ge=0.0, le=1.0)
    # Not in the seed (issue 15, roa13), with feedforward ≠ "none": while c = 1 and the
    # frames are fresh the fed leader velocity follows its estimate at up to this rate
    # (m/s², both ways; at least feedforward_fade_up/_down); 0 = off, as before
    # (ff_sources._Fed).
    feedforward_fade_confident_m_s2: float = _f(0.0, ge=0.0, le=20.0)
    # Not in the seed (issue 15, roa13), leader-following with feedforward ≠ "none": the
    # lever ℓ (m) at which the mismatch counts the rotation error about the optical axis
    # (a leader turning in place under the camera: its pattern's radius) instead of d*;
    # 0 = d* for every axis, as before (leader_velocity.rotation_speed).
    feedforward_mismatch_yaw_lever_m: float = _f(0.0, ge=0.0, le=100.0)
    # Not in the seed (issue 15, roa13), with feedforward_observer_drift_s: the law's
    # estimator is driven by the observer only while the confidence c ≥ this (its own
    # drift otherwise); 0 = always, as before (leader_velocity.LeaderVelocity).
    feedforward_observer_drift_gate: float = _f(0.0, ge=0.0, le=1.0)
    # Not in the seed (issue 15): search and re-engage after a loss; keep the pattern in view
    reacquire: Reacquire = _f(None)
    visibility: Visibility = _f(None)


@dataclass(frozen=True)
class Follow:
    """Leader-following objective: the desired relative pose (seed section 5)."""

    desired_height_m: float = _f(10.0, gt=0.0)  # above the leader's feature plane
    # [dx, dy] in the leader's frame (m, forward and right of the plate centre): the body
    # there, level and aligned with the leader, the gimbal aimed at the plate centre
    # (vtrack.geometry.formation.desired_view).  [0, 0]: the seed's pose straight above.
    desired_offset_m: list[float] = _f([0.0, 0.0], length=2)


@dataclass(frozen=True)
class Trajectory:
    """Appendix I desired path: a circle at constant altitude."""

    center_m: list[float] = _f([0.0, 25.0], length=2)
    radius_m: float = _f(25.0, gt=0.0)
    altitude_m: float = _f(10.0, gt=0.0)
    speed_m_s: float = _f(1.0, gt=0.0)
    start_angle_rad: float = _f(-math.pi / 2)
    clockwise: bool = _f(True)


@dataclass(frozen=True)
class MarkerRing:
    """ArUco markers centred on a circle, one every ``spacing_m`` of arc."""

    center_m: list[float] = _f([0.0, 0.0], length=2)
    radius_m: float = _f(25.0, gt=0.0)
    marker_size_m: float = _f(2.0, gt=0.0)
    spacing_m: float = _f(3.5, gt=0.0)


@dataclass(frozen=True)
class MarkerGrid:
    """ArUco markers on a square grid covering ``extent_m`` around ``center_m``."""

    center_m: list[float] = _f([0.0, 0.0], length=2)
    extent_m: list[float] = _f([4.0, 4.0], length=2, gt=0.0)
    marker_size_m: float = _f(0.35, gt=0.0)
    pitch_m: float = _f(0.5, gt=0.0)


@dataclass(frozen=True)
class Ground:
    """Static ground: texture and the coded-marker field for trajectory tracking."""

    texture_m_per_px: float = _f(0.02, gt=0.0, le=1.0)
    extent_margin_m: float = _f(20.0, ge=0.0)
    aruco_dictionary: str = _f("DICT_4X4_250", choices=("DICT_4X4_250", "DICT_5X5_250",
                                                        "DICT_6X6_250", "DICT_4X4_1000"))
    marker_clearance_m: float = _f(0.15, ge=0.0)
    grids: list[MarkerGrid] = _f([])
    rings: list[MarkerRing] = _f([])


@dataclass(frozen=True)
class ReferenceView:
    """Where the reference image F* is taken from (a nadir camera with its own A)."""

    position_m: list[float] = _f([0.0, 25.0, -60.0], length=3)
    yaw_rad: float = _f(0.0)
    width_px: int = _f(4000, ge=16, le=16384)
    height_px: int = _f(4000, ge=16, le=16384)
    focal_px: float = _f(3600.0, gt=0.0)


@dataclass(frozen=True)
class RunStep:
    """One ground-station step of ``sitl run``: a ``gcs`` command line (without ``gcs``)
    issued at simulated time ``at_s``.  ``{run_dir}`` expands to the run folder."""

    at_s: float = _f(0.0, ge=0.0)
    gcs: str = _f("")


@dataclass(frozen=True)
class Run:
    """How ``sitl run`` flies the scenario."""

    vehicle_start: str = _f("air", choices=("ground", "air"))  # air: the scenario's exact pose
    steps: list[RunStep] = _f([])
    control_rate_hz: float = _f(100.0, gt=0.0, le=1000.0)  # companion control periods / s
    telemetry_rate_hz: float = _f(250.0, gt=0.0, le=1000.0)  # ODOMETRY, gimbal status
    # lockstep: the vehicle integrates a period while the companion computes the next
    # command, which then applies one period later (docs/MAVLINK.md, "Lockstep").  The
    # default since turn 5: the 5-start SITL ladder is the same (0.779 vs 0.780 m, 0.0057
    # vs 0.0056 rad, none diverged), runs repeat sample for sample, the two processes
    # compute at the same time instead of taking turns
    lockstep_pipeline: bool = _f(True)


@dataclass(frozen=True)
class Companion:
    """The onboard companion's tuning (``sitl companion``'s flags override each key).
    Times are simulated seconds."""

    estimator_gain: float = _f(0.12, gt=0.0, le=1.0)  # share of a frame's innovation taken
    # Not in the seed (docs/ERRATA.md, options): the estimator's leader-motion drift rates
    # (gain per frame; 0 = the leader's terms set to zero between frames) and each frame's
    # correction spread over this many frame periods (0 = applied as a step).
    estimator_drift_gain: float = _f(0.0, ge=0.0, le=1.0)
    estimator_spread_frames: float = _f(0.0, ge=0.0, le=10.0)
    vision_latency_s: float = _f(0.02, ge=0.0, le=1.0)  # lockstep: exposure → result used
    offboard_after_s: float = _f(1.2, ge=0.0)  # setpoint stream before asking for OFFBOARD
    offboard_timeout_s: float = _f(5.0, gt=0.0)  # asked, never granted: give up (preempted)
    # Vision lost this long: hold.  1 s: the engagement transient from the seed's 5 m
    # start can hide the pattern for ~0.5 s, and holding at 0.5 made 4 of 5 perturbed
    # starts diverge.
    loss_hold_s: float = _f(1.0, gt=0.0)
    loss_stop_s: float = _f(3.0, gt=0.0)  # lost this long: stop streaming (vehicle failsafe)


@dataclass(frozen=True)
class Follower:
    """One follower of a fleet (``[[followers]]``, vtrack/config/fleet.py): its identity and
    what differs from the scenario's single follower.  Keys left out take the scenario's
    values; ``camera``, ``controller``, ``gimbal``, ``companion`` and ``vehicle`` tables are
    merged key by key over the scenario's.  The gimbal starts at the desired view's pan
    and tilt unless ``gimbal.initial_pan_rad`` / ``initial_tilt_rad`` say otherwise."""

    sysid: int = _f(1, ge=1, le=255)  # MAVLink system id = PX4 instance + 1
    # start, relative to the leader's start (as vehicle.initial_position_relative_to =
    # "leader"), m, axes of I; default: the desired position, as high as the scenario's start
    initial_position_m: list[float] = _f([], length=3)
    initial_rpy_rad: list[float] = _f([], length=3)  # default: the scenario's
    desired_offset_m: list[float] = _f([0.0, 0.0], length=2)  # follow.desired_offset_m
    desired_height_m: float = _f(0.0, ge=0.0)  # follow.desired_height_m (0: the scenario's)
    vehicle: Vehicle = _f(None)
    camera: Camera = _f(None)
    controller: Controller = _f(None)
    gimbal: Gimbal = _f(None)
    companion: Companion = _f(None)


@dataclass(frozen=True)
class Scenario:
    name: str = _f("unnamed")
    mode: str = _f("leader-follow", choices=("leader-follow", "track", "record"))
    description: str = _f("")
    seed: int = _f(1, ge=0)
    duration_s: float = _f(60.0, gt=0.0)
    vehicle: Vehicle = _f(None)
    gimbal: Gimbal = _f(None)
    camera: Camera = _f(None)
    leader: Leader = _f(None)
    controller: Controller = _f(None)
    follow: Follow = _f(None)
    trajectory: Trajectory = _f(None)
    ground: Ground = _f(None)
    reference: ReferenceView = _f(None)
    run: Run = _f(None)
    companion: Companion = _f(None)
    # a fleet: several followers of one leader in one world (vtrack/config/fleet.py);
    # empty: the one follower the sections above describe
    followers: list[Follower] = _f([])
    # fleet: any two followers closer than this (m) is an event of the run (0: not checked)
    min_separation_m: float = _f(0.0, ge=0.0)


# --------------------------------------------------------------------------- parsing

_TYPE_NAMES = {float: "a number", int: "an integer", str: "a string", bool: "true or false"}


def _check_scalar(tp, value, key):
    if tp is bool:
        if not isinstance(value, bool):
            raise ScenarioError(key, f"must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(key, f"must be an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ScenarioError(key, f"must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ScenarioError(key, f"must be finite, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ScenarioError(key, f"must be a string, got {value!r}")
        return value
    raise TypeError(tp)


def _check_range(meta, value, key):
    for op, test, word in (("gt", lambda a, b: a > b, ">"), ("ge", lambda a, b: a >= b, ">="),
                           ("lt", lambda a, b: a < b, "<"), ("le", lambda a, b: a <= b, "<=")):
        if op in meta and not test(value, meta[op]):
            raise ScenarioError(key, f"must be {word} {meta[op]:g}, got {value!r}")
    if "choices" in meta and value not in meta["choices"]:
        choices = ", ".join(repr(c) for c in meta["choices"])
        raise ScenarioError(key, f"must be one of {choices}, got {value!r}")


def _parse_value(tp, meta, value, key):
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ScenarioError(key, f"must be a table, got {value!r}")
        return _parse_table(tp, value, key)
    if origin is list:
        (item_tp,) = typing.get_args(tp)
        if not isinstance(value, list):
            raise ScenarioError(key, f"must be an array, got {value!r}")
        if "length" in meta and len(value) != meta["length"]:
            raise ScenarioError(key, f"must have {meta['length']} elements, got {len(value)}")
        out = []
        for i, item in enumerate(value):
            ik = f"{key}[{i}]"
            if typing.get_origin(item_tp) is list:
                (inner,) = typing.get_args(item_tp)
                if not isinstance(item, list):
                    raise ScenarioError(ik, f"must be an array, got {item!r}")
                if "item_length" in meta and len(item) != meta["item_length"]:
                    raise ScenarioError(ik, f"must have {meta['item_length']} elements, "
                                            f"got {len(item)}")
                out.append([_check_scalar(inner, x, f"{ik}[{j}]") for j, x in enumerate(item)])
            elif dataclasses.is_dataclass(item_tp):
                if not isinstance(item, dict):
                    raise ScenarioError(ik, f"must be a table, got {item!r}")
                out.append(_parse_table(item_tp, item, ik))
            else:
                x = _check_scalar(item_tp, item, ik)
                _check_range(meta, x, ik)
                out.append(x)
        return out
    value = _check_scalar(tp, value, key)
    _check_range(meta, value, key)
    return value


def _parse_table(cls, table: dict, prefix: str):
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for k in table:
        if k not in fields:
            key = f"{prefix}.{k}" if prefix else k
            known = ", ".join(sorted(fields))
            raise ScenarioError(key, f"unknown key (known here: {known})")
    kwargs = {}
    for name, f in fields.items():
        key = f"{prefix}.{name}" if prefix else name
        tp = hints[name]
        if name in table:
            kwargs[name] = _parse_value(tp, f.metadata, table[name], key)
        elif dataclasses.is_dataclass(tp):
            kwargs[name] = _parse_table(tp, {}, key)
    obj = cls(**kwargs)
    _cross_checks(obj, prefix)
    return obj


def _cross_checks(obj, prefix):
    """Constraints between keys of one table."""
    def k(name):
        return f"{prefix}.{name}" if prefix else name

    if isinstance(obj, Leader):
        if obj.pattern_inner_m >= obj.pattern_outer_m:
            raise ScenarioError(k("pattern_inner_m"), "must be smaller than pattern_outer_m "
                                f"({obj.pattern_outer_m:g}), got {obj.pattern_inner_m:g}")
    if isinstance(obj, LeaderPath) and obj.kind == "waypoints":
        if len(obj.waypoints) < 2:
            raise ScenarioError(k("waypoints"), "needs at least two [t_s, x_m, y_m] points")
        ts = [p[0] for p in obj.waypoints]
        for i in range(1, len(ts)):
            if ts[i] <= ts[i - 1]:
                raise ScenarioError(f"{k('waypoints')}[{i}][0]",
                                    f"times must increase strictly, got {ts[i]:g} after "
                                    f"{ts[i - 1]:g}")
    if isinstance(obj, Controller):
        # det B2 = δ3 α1 / m (43), (121): δ3 = 0 makes B̄ singular at every pan angle (the
        # pan-dependent condition α1 ≠ 0 is checked with the gimbal's range, see
        # autopilot/control/leader_follower.check_remark6).
        obs = obj.feedforward_velocity_observer
        if obs and (len(obs) not in (2, 3) or not 0.0 < obs[0] <= 1.0):
            raise ScenarioError(k("feedforward_velocity_observer"), "needs [] or [α, β] or "
                                f"[α, β, γ] with 0 < α <= 1, β, γ >= 0, got {obs}")
        lo, hi = obj.feedforward_fade_mismatch_m_s
        if not 0.0 <= lo < hi:
            raise ScenarioError(k("feedforward_fade_mismatch_m_s"), "needs 0 <= full < zero "
                                f"(m/s), got {obj.feedforward_fade_mismatch_m_s}")
        if obj.delta[2] == 0.0:
            raise ScenarioError(k("delta"), "B̄ of (41)-(43) is singular: Remark 6 needs "
                                f"δ3 ≠ 0, got {obj.delta}")
    if isinstance(obj, Scenario) and obj.followers:
        if obj.mode != "leader-follow":
            raise ScenarioError("followers", f"a fleet follows a leader: mode must be "
                                f"'leader-follow', got {obj.mode!r}")
        seen = {}
        for i, f in enumerate(obj.followers):
            if f.sysid in seen:
                raise ScenarioError(f"followers[{i}].sysid", f"{f.sysid} is also "
                                    f"followers[{seen[f.sysid]}]'s: each follower its own id")
            seen[f.sysid] = i
    if isinstance(obj, Companion) and obj.loss_stop_s < obj.loss_hold_s:
        raise ScenarioError(k("loss_stop_s"), f"must be >= loss_hold_s ({obj.loss_hold_s:g}): "
                            f"streaming stops after holding, got {obj.loss_stop_s:g}")
    if isinstance(obj, MarkerGrid) and obj.pitch_m <= obj.marker_size_m:
        raise ScenarioError(k("pitch_m"), f"must exceed marker_size_m ({obj.marker_size_m:g}) "
                            f"so markers do not touch, got {obj.pitch_m:g}")
    if isinstance(obj, MarkerRing) and obj.spacing_m <= obj.marker_size_m:
        raise ScenarioError(k("spacing_m"), f"must exceed marker_size_m "
                            f"({obj.marker_size_m:g}), got {obj.spacing_m:g}")


def parse(table: dict, source: str | None = None) -> Scenario:
    """Validate a TOML table (as ``tomllib`` returns it) into a :class:`Scenario`."""
    try:
        return _parse_table(Scenario, table, "")
    except ScenarioError as e:
        if source and not e.source:
            raise ScenarioError(e.key, e.message, source) from None
        raise

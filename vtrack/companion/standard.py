"""The pure parts of the companion's standard link (``sitl companion --mavlink URL --video
URL``, :mod:`vtrack.companion.standard_link`): clock mapping, calibration, thrust.

No sockets, no threads, no wall clock read here: times come in as arguments.

**Clocks.**  Three clocks meet on a real drone: the companion's own monotonic clock
(``local``), the autopilot's boot clock (``ap``: ODOMETRY.time_usec, what the companion's
core runs on) and the camera's stream clock (``pts``: the RTP timestamp at 90 kHz, as
FFmpeg's RTP demuxer unwraps it, relative to the first packet received).

- local → ap: MAVLink's TIMESYNC protocol (https://mavlink.io/en/services/timesync.html).
  The companion sends ``tc1 = 0, ts1 = local ns``; the autopilot answers ``tc1 = its ns,
  ts1`` echoed.  With the answer received at local ``now``, the offset (ap − local) lies
  in [tc1 − now, tc1 − ts1]: its midpoint ``tc1 − (ts1 + now)/2`` is the estimate and half
  the round trip ``(now − ts1)/2`` a hard bound on its error (:func:`timesync_sample`).
  :class:`TimeSync` fits the offset and its rate through the answers of least round trip
  among the recent ones (as NTP's clock filter), so a late answer never spoils the
  estimate and a clock at another rate (a SITL slower than real time) is followed; it
  re-locks on a jump.  A *stopped* autopilot clock (a paused simulator: ``sitl vehicle
  --paused``, gz sim without ``-r``; PX4's lockstep time does not advance either) answers
  with the same tc1 twice: the map is then unknown, not a line of rate −1, so the
  samples are dropped and the map stays unlocked until an answer shows the clock running
  (``stopped``, ``starts``).
- pts → ap: the stream has no sender report with a wall clock (a camera's RTCP SR
  would give one in *its* clock), so the map is learnt from arrivals, each stamped in the
  autopilot's time through TIMESYNC: each decoded frame gives ``d = arrival − pts``, the
  exposure-to-arrival delay plus a constant; the least
  ``d`` over a sliding window (:class:`StreamClock`) is the frame that came through
  fastest.  Exposure is then ``pts + d_min − fixed_delay_s``, where ``fixed_delay_s`` is
  the pipeline's least exposure → decoded delay (sensor readout, encoder, network,
  decoder), which arrivals alone cannot see: a bias the caller states (``--video-delay``;
  0 by default: exposure times are then late by that least delay, and measured exposure →
  command latencies short by it).  The *uncertainty* of the map is measured: the spread of
  ``d`` above its least value (p90 − min over the window, the arrival jitter) plus the
  TIMESYNC bound.

**Thrust.**  PX4's offboard thrust is normalised, 0..1, with the hover value a property of
the airframe that PX4 reports as MPC_THR_HOVER; its own position controller maps a
collective acceleration to thrust linearly through (0, 0) and (g, MPC_THR_HOVER)
(``PositionControl``: ``thr = a · hover / g``).  :func:`px4_thrust` does the same with the
seed's u1 (N, ≤ 0 lifts): ``thrust = hover · |u1| / (m g)``, clipped to 0..1.

**Calibration.**  :func:`load_calibration`: OpenCV's calibration file
(``camera_matrix``, ``distortion_coefficients``, ``image_width``, ``image_height``, as
``calibrateCamera``'s sample writes it with ``cv::FileStorage``) → :class:`Intrinsics` +
distortion; :func:`scale_intrinsics` for a stream at another resolution of the same aspect.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from vtrack.geometry.camera import Intrinsics

__all__ = ["timesync_sample", "TimeSync", "StreamClock", "px4_thrust", "hover_from_airframe",
           "HoverThrustEstimator",
           "load_calibration", "scale_intrinsics", "CalibrationError", "percentile",
           "parse_sdp", "rtp_header", "H264Depacketizer"]


# ------------------------------------------------------------------------ TIMESYNC
def timesync_sample(ts1_local_ns: int, tc1_remote_ns: int, now_local_ns: int):
    """One TIMESYNC round trip → (offset_ns = remote − local, half_rtt_ns).  The true
    offset lies within ``offset ± half_rtt`` (the answer was stamped between sending and
    receiving).  Raises ValueError for an answer received before it was asked."""
    rtt = int(now_local_ns) - int(ts1_local_ns)
    if rtt < 0:
        raise ValueError(f"TIMESYNC answer {-rtt} ns before its request")
    offset = int(tc1_remote_ns) - (int(ts1_local_ns) + int(now_local_ns)) // 2
    return offset, rtt // 2


class TimeSync:
    """local → autopilot time from TIMESYNC samples (module docstring), with the rate.

    ``add(ts1, tc1, now)`` per answer.  The answers of the last ``window_s`` whose round
    trip is at most the median (or within ``rtt_slack`` of the least) are the *good*
    ones; the offset (ap −
    local) is a line through them, fitted weighted by 1 / round trip, so a clock running
    at another rate (PX4 SITL or vtrack's vehicle slower than real time on a loaded
    machine; a crystal's ppm on a real drone) is followed, not lagged; ``bound_ns`` is
    the least half round trip plus the fit's residual.  A sample far off the line
    (``jump_s`` beyond its own and the line's bound) is an outlier (an answer stamped
    late: no clock) and is set aside (``outliers``); ``confirm`` outliers in a row that
    agree with each other are a jump (the autopilot rebooted, the sim restarted): the
    filter starts over from them (``resets``).  Two answers with the same tc1 mean a
    stopped clock (module docstring): unlocked until it runs, then started over from its
    first running answer (``starts``)."""

    STOP_APART_NS = 5_000_000  # same tc1 in answers ≥ 5 ms apart: a stopped clock

    def __init__(self, window_s: float = 2.0, jump_s: float = 0.5, confirm: int = 3,
                 rtt_slack: float = 2.0):
        self.window_ns = int(window_s * 1e9)
        self.jump_ns = int(jump_s * 1e9)
        self.confirm, self.rtt_slack = confirm, rtt_slack
        self.samples: deque = deque()  # (local now ns, offset ns, half rtt ns)
        self.n = 0
        self.resets = self.outliers = 0
        self._odd: list = []  # consecutive outliers
        self._fit = None  # (t0 ns, offset at t0 ns, rate ns/s, bound ns)
        self._fitted = False
        self.rtts_ns: deque = deque(maxlen=1000)  # for the summary
        self._last_tc1: int | None = None
        self._last_now = 0
        self.stopped = False  # the autopilot's clock answered twice with one time
        self.starts = 0  # times it was seen to run again after a stop
        self.stopped_answers = 0

    @property
    def locked(self) -> bool:
        return self._fit is not None and not self.stopped

    @property
    def last_remote_s(self) -> float | None:
        """The autopilot's time in the newest answer (s)."""
        return None if self._last_tc1 is None else self._last_tc1 * 1e-9

    @property
    def answered(self) -> bool:
        """The autopilot answers TIMESYNC (its clock may still be stopped)."""
        return self._last_tc1 is not None

    def add(self, ts1_local_ns: int, tc1_remote_ns: int, now_local_ns: int) -> bool:
        """An answer; False if refused (negative round trip)."""
        try:
            off, half = timesync_sample(ts1_local_ns, tc1_remote_ns, now_local_ns)
        except ValueError:
            return False
        self.n += 1
        self.rtts_ns.append(2 * half)
        prev, prev_now = self._last_tc1, self._last_now
        self._last_tc1, self._last_now = int(tc1_remote_ns), int(now_local_ns)
        # the same time in answers received apart (two answered in one step of a stalled
        # autopilot arrive together: not a stop)
        if prev == self._last_tc1:
            if now_local_ns - prev_now < self.STOP_APART_NS:
                self._last_now = prev_now
                return True  # the same instant again: nothing new
            self.stopped = True  # paused: no map until it runs (nothing to place anyway)
            self.stopped_answers += 1
            self.samples.clear()
            self._odd, self._fit, self._fitted = [], None, False
            return True
        if self.stopped:  # it runs again: start over from this answer
            self.stopped = False
            self.starts += 1
        smp = (int(now_local_ns), off, half)
        if self._fit is not None:
            pred, bound = self._predict(smp[0])
            if not self._fitted:  # no rate yet: allow a clock up to 25 % off ours
                bound += abs(smp[0] - self._fit[0]) // 4
            if abs(off - pred) > half + bound + self.jump_ns:
                self.outliers += 1
                if self._odd and abs(off - self._odd[-1][1]) > half + self._odd[-1][2] + \
                        self.jump_ns + abs(smp[0] - self._odd[-1][0]) // 10:
                    self._odd = []
                self._odd.append(smp)
                if len(self._odd) < self.confirm:
                    return True
                self.samples.clear()
                self.resets += 1
                self.samples.extend(self._odd)
                self._odd = []
                self._refit()
                return True
        self._odd = []
        self.samples.append(smp)
        while len(self.samples) > 1 and now_local_ns - self.samples[0][0] > self.window_ns:
            self.samples.popleft()
        self._refit()
        return True

    def _refit(self):
        least = min(x[2] for x in self.samples)
        med = float(np.median([x[2] for x in self.samples]))
        # the better half by round trip (and any within rtt_slack of the least)
        good = [x for x in self.samples
                if x[2] <= max(med, self.rtt_slack * least + 500_000)]
        span = lambda xs: xs[-1][0] - xs[0][0]  # noqa: E731
        t0 = good[-1][0]
        if len(good) >= 3 and span(good) > 0.3e9:
            t = np.array([(x[0] - t0) * 1e-9 for x in good])
            o = np.array([float(x[1] - good[-1][1]) for x in good])
            w = 1.0 / (np.array([x[2] for x in good], dtype=float) + 1e5) ** 2
            A = np.column_stack((np.ones_like(t), t)) * w[:, None]
            (c0, rate), *_ = np.linalg.lstsq(A, o * w, rcond=None)
            resid = float(np.sqrt(np.average((o - c0 - rate * t) ** 2, weights=w)))
            self._fit = (t0, good[-1][1] + c0, float(rate), least + resid)
            self._fitted = True
        else:
            self._fitted = False
            best = min(good, key=lambda x: x[2])
            self._fit = (best[0], best[1], 0.0, float(best[2]))

    def _predict(self, local_ns: int):
        t0, o0, rate, bound = self._fit
        return o0 + rate * (local_ns - t0) * 1e-9, bound

    @property
    def offset_ns(self) -> int | None:
        """The offset now (at the newest good sample)."""
        return None if self._fit is None else int(self._fit[1])

    @property
    def rate(self) -> float | None:
        """d(ap − local)/d(local): 0 for two clocks at the same rate."""
        return None if self._fit is None else self._fit[2] * 1e-9  # the fit's is ns/s

    @property
    def bound_ns(self) -> int | None:
        return None if self._fit is None else int(self._fit[3])

    def to_ap(self, local_s: float) -> float | None:
        """Local monotonic seconds → autopilot seconds (None before the first answer)."""
        if self._fit is None:
            return None
        off, _ = self._predict(int(local_s * 1e9))
        return local_s + off * 1e-9

    def stats(self) -> dict:
        r = np.asarray(self.rtts_ns, dtype=float) * 1e-6
        return {"samples": self.n, "resets": self.resets, "outliers": self.outliers,
                "stopped": self.stopped, "stopped_answers": self.stopped_answers,
                "starts": self.starts,
                "offset_s": None if self.offset_ns is None else self.offset_ns * 1e-9,
                "rate": self.rate,
                "bound_ms": None if self.bound_ns is None else self.bound_ns * 1e-6,
                "rtt_ms": None if r.size == 0 else {"p50": percentile(r, 50),
                                                     "p99": percentile(r, 99)}}


# ------------------------------------------------------------------------ stream clock
class StreamClock:
    """Stream time (pts, s) → time of exposure, learnt from arrivals (module docstring),
    in the clock the arrivals are given in (the standard link gives them in the
    autopilot's, through :class:`TimeSync`: a stream stamped by the autopilot's clock, as
    in SITL, then maps at rate 1 however fast the sim runs).  ``add(pts_s, arrival_s)``
    per decoded frame returns that frame's exposure time; ``jitter_s`` is p90 − min of ``arrival − pts`` over the window.  A pts
    that jumps (a new stream, the sender restarted: ``d`` off its least by more than
    ``jump_s``) starts over."""

    def __init__(self, window_s: float = 2.0, fixed_delay_s: float = 0.0, jump_s: float = 1.0):
        if not (math.isfinite(fixed_delay_s) and 0.0 <= fixed_delay_s < 1.0):
            raise ValueError(f"video delay {fixed_delay_s!r}: must be 0 ≤ s < 1")
        self.window_s, self.fixed_delay_s, self.jump_s = window_s, fixed_delay_s, jump_s
        self.d: deque = deque()  # (arrival s, d = arrival − pts)
        self.resets = 0
        self.n = 0

    def add(self, pts_s: float, arrival_s: float) -> float:
        d = float(arrival_s) - float(pts_s)
        if self.d and abs(d - self.d_min) > self.jump_s:
            self.d.clear()
            self.resets += 1
        self.d.append((float(arrival_s), d))
        while len(self.d) > 2 and arrival_s - self.d[0][0] > self.window_s:
            self.d.popleft()
        self.n += 1
        return self.exposure(pts_s)

    @property
    def d_min(self) -> float:
        return min(x[1] for x in self.d)

    def exposure(self, pts_s: float) -> float:
        """Local time of exposure of a frame stamped ``pts_s``."""
        return float(pts_s) + self.d_min - self.fixed_delay_s

    @property
    def jitter_s(self) -> float:
        if not self.d:
            return 0.0
        a = np.fromiter((x[1] for x in self.d), float)
        return float(np.percentile(a, 90) - a.min())


# ------------------------------------------------------------------------ thrust
def px4_thrust(u1_n: float, mass_kg: float, gravity: float, hover: float) -> float:
    """PX4's normalised collective thrust (0..1) for the seed's u1 (N, ≤ 0 lifts):
    ``hover · |u1| / (m g)``, linear through (0, 0) and (m g, MPC_THR_HOVER) as PX4's
    position controller assumes; clipped to 0..1 (u1 > 0, a downward force, is 0)."""
    if not (0.0 < hover < 1.0):
        raise ValueError(f"hover thrust {hover!r}: must be in (0, 1)")
    f = max(0.0, -float(u1_n))
    return min(1.0, hover * f / (mass_kg * gravity))


class HoverThrustEstimator:
    """PX4's hover-thrust estimator (``mc_hover_thrust_estimator``, a zero-order EKF of one
    state) for the companion's standard link: the normalised thrust that holds the
    airframe, learnt in flight from the thrust it commands and the specific force the
    autopilot's IMU measures (HIGHRES_IMU ``zacc``, body FRD, m/s²).

    Model, as PX4's own position controller assumes (:func:`px4_thrust`): thrust is linear
    in the normalised command through (0, 0) and (hover, g), so the specific force along
    the body's up axis is ``f = −zacc = g · T / T_h``, T the command and T_h the hover
    thrust.  PX4's estimator uses the vertical acceleration of its local position with the
    vertical thrust component; along the body axis the IMU gives the same without the
    tilt (and without differentiating a velocity).

    Per sample: predict ``P += q² dt²`` (random walk of T_h, PX4's HTE_HT_NOISE per s),
    linearise ``H = −g T / T_h²``, innovation ``ν = f − g T / T_h`` of variance
    ``S = H P H + R``; a sample whose test ratio ``ν² / (γ² S)`` exceeds 1 (γ = HTE_ACC_GATE,
    3) is not fused (counted); else ``K = P H / S``, ``T_h += K ν``, ``P = (1 − K H) P``.
    R, the accelerometer's noise as the filter sees it (vibration, drag, turbulence, the
    thrust's own lag), is learnt from the residuals as PX4 does (a low-pass over
    ``ν_post² + H P H`` with time constant ``noise_tau_s``, kept in [0.01, 400]).
    A persistent bias (the low-passed signed test ratio beyond ±0.2: the hover thrust
    changed, a payload dropped, a battery sagging) bumps P by 10³ q² dt² a sample, as
    PX4's ``bumpStateVariance``, so the filter moves on instead of trusting its past.
    ``valid`` once ``std`` ≤ ``valid_std`` after ``min_samples`` fused (PX4 publishes
    ``valid`` on a variance bound too), as the position controller then uses it
    (MPC_USE_HTE).  T_h stays in [0.05, 0.95].  Samples with a saturated or tiny command
    (T outside [t_min, t_max]) say nothing of T_h and are skipped by :meth:`update`.
    """

    def __init__(self, hover0: float = 0.5, std0: float = 0.1, process_std_per_s: float = 0.0036,
                 acc_var0: float = 5.0, gate: float = 3.0, noise_tau_s: float = 2.0,
                 valid_std: float = 0.005, min_samples: int = 100, gravity: float = 9.81,
                 t_min: float = 0.05, t_max: float = 0.95):
        if not 0.0 < hover0 < 1.0:
            raise ValueError(f"hover thrust {hover0!r}: must be in (0, 1)")
        self.x, self.P = float(hover0), float(std0) ** 2
        self.q2 = float(process_std_per_s) ** 2
        self.R = float(acc_var0)
        self.gate, self.tau, self.g = float(gate), float(noise_tau_s), float(gravity)
        self.valid_std, self.min_samples = float(valid_std), int(min_samples)
        self.t_min, self.t_max = float(t_min), float(t_max)
        self.fused = self.rejected = self.skipped = self.bumps = 0
        self.last_ratio = self.ratio_lpf = 0.0

    @property
    def std(self) -> float:
        return math.sqrt(self.P)

    @property
    def valid(self) -> bool:
        return self.fused >= self.min_samples and self.std <= self.valid_std

    def update(self, thrust: float, f_up: float, dt: float) -> bool:
        """One IMU sample: ``thrust`` the normalised command in force over it, ``f_up`` the
        specific force along the body's up axis (−zacc, m/s²), ``dt`` since the last
        sample (s).  Returns whether it was fused."""
        if not (math.isfinite(thrust) and math.isfinite(f_up) and math.isfinite(dt)):
            self.skipped += 1
            return False
        self.P += self.q2 * max(0.0, dt) ** 2
        if not self.t_min <= thrust <= self.t_max:
            self.skipped += 1
            return False
        x, g = self.x, self.g
        H = -g * thrust / (x * x)
        nu = f_up - g * thrust / x
        S = H * self.P * H + self.R
        self.last_ratio = nu * nu / (self.gate ** 2 * S)
        b = max(0.0, dt) / (1.0 + max(0.0, dt))  # the signed ratio, low-passed over 1 s
        self.ratio_lpf = (1 - b) * self.ratio_lpf + b * math.copysign(
            min(self.last_ratio, 1.0), nu)
        if abs(self.ratio_lpf) > 0.2:
            self.P += 1e3 * self.q2 * max(0.0, dt) ** 2
            self.bumps += 1
        if self.last_ratio > 1.0:
            self.rejected += 1
            return False
        K = self.P * H / S
        self.x = min(0.95, max(0.05, x + K * nu))
        self.P = max((1.0 - K * H) * self.P, 1e-10)
        a = max(0.0, dt) / (self.tau + max(0.0, dt))  # the residual after the update
        H = -g * thrust / (self.x * self.x)
        res = f_up - g * thrust / self.x
        self.R = min(400.0, max(0.01, (1 - a) * self.R + a * (res * res + H * self.P * H)))
        self.fused += 1
        return True

    def stats(self) -> dict:
        return {"hover_thrust": self.x, "std": self.std, "valid": self.valid,
                "fused": self.fused, "rejected": self.rejected, "skipped": self.skipped,
                "bumps": self.bumps,
                "acc_noise_std_m_s2": math.sqrt(self.R)}


def hover_from_airframe(mass_kg: float, gravity: float, thrust_max_n: float) -> float:
    """The hover thrust a linear 0..thrust_max actuator gives (no MPC_THR_HOVER read)."""
    return mass_kg * gravity / thrust_max_n


# ------------------------------------------------------------------------ calibration
class CalibrationError(ValueError):
    pass


@dataclass(frozen=True)
class Calibration:
    K: Intrinsics
    dist: np.ndarray | None  # OpenCV's (k1, k2, p1, p2[, k3...]); None: no distortion
    source: str

    @property
    def distorted(self) -> bool:
        return self.dist is not None and bool(np.any(self.dist != 0))


def load_calibration(path) -> Calibration:
    """OpenCV calibration YAML/JSON → :class:`Calibration`.  Raises CalibrationError with
    one line."""
    from vtrack.companion.vision.result import VisionError
    from vtrack.companion.vision.reference import load_intrinsics

    try:
        A, dist, (w, h) = load_intrinsics(str(path))
    except VisionError as e:
        raise CalibrationError(f"--calibration {path}: {e}") from None
    except SystemError:  # OpenCV's parser on garbage
        raise CalibrationError(f"--calibration {path}: not an OpenCV calibration file") \
            from None
    if dist is not None:
        dist = np.asarray(dist, dtype=np.float64).ravel()
        if dist.size not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(dist)):
            raise CalibrationError(f"--calibration {path}: distortion_coefficients has "
                                   f"{dist.size} values (OpenCV takes 4, 5, 8, 12 or 14)")
    if A[0, 1] != 0:
        raise CalibrationError(f"--calibration {path}: skewed camera_matrix (A[0,1] = "
                               f"{A[0, 1]:g}) is not supported")
    return Calibration(Intrinsics(w, h, float(A[0, 0]), float(A[1, 1]), float(A[0, 2]),
                                  float(A[1, 2])), dist, str(path))


def scale_intrinsics(K: Intrinsics, width: int, height: int) -> Intrinsics:
    """The same camera at another resolution of the same aspect (a stream scaled by the
    encoder).  Pixel centres at integer coordinates (OpenCV): u' = (u + ½) s − ½.
    Raises CalibrationError if the aspect differs (cropped, not scaled)."""
    if (width, height) == (K.width, K.height):
        return K
    sx, sy = width / K.width, height / K.height
    if abs(sx - sy) > 0.01 * max(sx, sy):
        raise CalibrationError(f"the stream is {width}x{height}, the calibration "
                               f"{K.width}x{K.height}: not the same aspect (calibrate at "
                               "the stream's resolution)")
    return Intrinsics(width, height, K.fx * sx, K.fy * sy, (K.cx + 0.5) * sx - 0.5,
                      (K.cy + 0.5) * sy - 0.5)


def percentile(a, q: float) -> float:
    return float(np.percentile(np.asarray(a, dtype=float), q))


# ------------------------------------------------------------------------ RTP/H.264 in
def parse_sdp(text: str) -> dict:
    """The one video stream of an SDP description (RFC 4566): ``{"host", "port", "pt",
    "encoding", "clock_hz"}``.  Raises ValueError when there is no ``m=video`` line."""
    host, media, rtpmap = None, None, {}
    for line in text.splitlines():
        line = line.strip()
        if line.startswith("c=") and (media is None or host is None):
            parts = line[2:].split()
            if len(parts) >= 3:
                host = parts[2].split("/")[0]
        elif line.startswith("m=video") and media is None:
            parts = line[2:].split()
            if len(parts) < 4 or not parts[1].split("/")[0].isdigit():
                raise ValueError(f"SDP: bad media line {line!r}")
            media = (int(parts[1].split("/")[0]), parts[2], [int(p) for p in parts[3:]
                                                              if p.isdigit()])
        elif line.startswith("a=rtpmap:"):
            k, _, v = line[len("a=rtpmap:"):].partition(" ")
            if k.isdigit():
                enc, _, clk = v.partition("/")
                rtpmap[int(k)] = (enc.upper(), int(clk.split("/")[0]) if clk[:1].isdigit() else 0)
    if media is None:
        raise ValueError("SDP: no m=video line")
    port, proto, pts = media
    pt = pts[0] if pts else 96
    enc, clk = rtpmap.get(pt, ("", 0))
    return {"host": host or "0.0.0.0", "port": port, "proto": proto, "pt": pt,
            "encoding": enc, "clock_hz": clk}


def rtp_header(pkt: bytes):
    """(payload type, marker, sequence, timestamp, ssrc, payload) of an RTP packet
    (RFC 3550: CSRCs, extension and padding skipped), or None if it is not one."""
    if len(pkt) < 12 or pkt[0] >> 6 != 2:
        return None
    cc, x, p = pkt[0] & 0x0F, pkt[0] & 0x10, pkt[0] & 0x20
    off = 12 + 4 * cc
    if x:
        if len(pkt) < off + 4:
            return None
        off += 4 + 4 * int.from_bytes(pkt[off + 2:off + 4], "big")
    end = len(pkt) - (pkt[-1] if p else 0)
    if off > end:
        return None
    return (pkt[1] & 0x7F, bool(pkt[1] & 0x80), int.from_bytes(pkt[2:4], "big"),
            int.from_bytes(pkt[4:8], "big"), int.from_bytes(pkt[8:12], "big"), pkt[off:end])


class H264Depacketizer:
    """RTP → H.264 access units (RFC 6184, non-interleaved: single NAL units, STAP-A,
    FU-A), an access unit complete at its **marker bit** — FFmpeg's RTP demuxer instead
    runs its H.264 parser, which closes a frame only when the next one starts: a frame
    period of latency (33 ms at 30 fps) that a controller should not carry.
    ``push(packet)`` → ``[(rtp timestamp, Annex B bytes)]`` of the access units it
    completed; an access unit with a lost packet (sequence gap) is dropped (``lost``)."""

    SC = b"\x00\x00\x00\x01"

    def __init__(self, pt: int | None = None):
        self.pt = pt
        self.nals: list = []
        self.ts = None
        self.fu: bytearray | None = None
        self.next_seq = None
        self.broken = False
        self.lost = self.foreign = self.packets = 0

    def push(self, pkt: bytes) -> list:
        h = rtp_header(pkt)
        if h is None or (self.pt is not None and h[0] != self.pt):
            self.foreign += 1
            return []
        _pt, marker, seq, ts, _ssrc, pl = h
        self.packets += 1
        out = []
        if self.next_seq is not None and seq != self.next_seq:
            self.broken = True  # a packet lost (or reordered): this access unit is damaged
        self.next_seq = (seq + 1) & 0xFFFF
        if self.ts is not None and ts != self.ts and self.nals:
            self._reset(lost=True)  # a new frame began without the old one's marker
        self.ts = ts
        if pl:
            typ = pl[0] & 0x1F
            if 1 <= typ <= 23:
                self.nals.append(bytes(pl))
            elif typ == 24:  # STAP-A: 16-bit sizes
                i = 1
                while i + 2 <= len(pl):
                    n = int.from_bytes(pl[i:i + 2], "big")
                    self.nals.append(bytes(pl[i + 2:i + 2 + n]))
                    i += 2 + n
            elif typ == 28 and len(pl) >= 2:  # FU-A
                start, end = pl[1] & 0x80, pl[1] & 0x40
                if start:
                    self.fu = bytearray([(pl[0] & 0xE0) | (pl[1] & 0x1F)])
                if self.fu is None:
                    self.broken = True
                else:
                    self.fu += pl[2:]
                    if end:
                        self.nals.append(bytes(self.fu))
                        self.fu = None
        if marker:
            if self.nals and not self.broken:
                out.append((ts, b"".join(self.SC + n for n in self.nals)))
                self._reset(lost=False)
            else:
                self._reset(lost=bool(self.nals) or self.broken)
        return out

    def _reset(self, lost: bool):
        if lost:
            self.lost += 1
        self.nals, self.fu, self.broken = [], None, False

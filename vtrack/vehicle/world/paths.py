"""Ground paths for the leader robot: pure functions of time.

Every path gives, at time t (s), the planar position (x, y) in I (NED: x north, y east),
the heading ψ (rad, from north towards east, i.e. about I's down axis) and their rates.
The leader's body frame L is x forward, y right, z down, so R_I_L = Rz(ψ).

Kinds: ``circle`` (the seed's section 5; default 10 m radius, 0.5 m/s), ``line``,
``figure-eight`` (lemniscate of Gerono) and ``waypoints`` (timed, linear in between,
heading along the current segment, held while stopped and after the last).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["PathSample", "Circle", "Line", "FigureEight", "Waypoints", "Delayed", "make_path"]


@dataclass(frozen=True)
class PathSample:
    xy: np.ndarray  # position (m), I
    vxy: np.ndarray  # velocity (m/s), I
    heading: float  # ψ (rad)
    heading_rate: float  # ψ̇ (rad/s)


@dataclass(frozen=True)
class Circle:
    center: tuple = (0.0, 0.0)
    radius: float = 10.0
    speed: float = 0.5
    start_angle: float = 0.0  # polar angle of the start point about the centre (rad)
    clockwise: bool = False  # seen from above (against NED's down axis): True turns right

    def __call__(self, t: float) -> PathSample:
        # In NED seen from above, increasing polar angle atan2(y, x) turns clockwise.
        s = 1.0 if self.clockwise else -1.0
        rate = s * self.speed / self.radius
        a = self.start_angle + rate * t
        c, sn = math.cos(a), math.sin(a)
        xy = np.array([self.center[0] + self.radius * c, self.center[1] + self.radius * sn])
        vxy = np.array([-self.radius * sn * rate, self.radius * c * rate])
        return PathSample(xy, vxy, math.atan2(vxy[1], vxy[0]), rate)


@dataclass(frozen=True)
class Line:
    start: tuple = (0.0, 0.0)
    heading: float = 0.0
    speed: float = 0.5

    def __call__(self, t: float) -> PathSample:
        d = np.array([math.cos(self.heading), math.sin(self.heading)])
        return PathSample(np.asarray(self.start, dtype=float) + d * self.speed * t,
                          d * self.speed, self.heading, 0.0)


@dataclass(frozen=True)
class FigureEight:
    """Lemniscate of Gerono: x = a sin(Ωt), y = (a/2) sin(2Ωt), around ``center``."""

    center: tuple = (0.0, 0.0)
    size: float = 10.0  # a: half-length of the eight (m)
    period: float = 120.0  # time for one full eight (s)

    def __call__(self, t: float) -> PathSample:
        a, W = self.size, 2.0 * math.pi / self.period
        s1, c1 = math.sin(W * t), math.cos(W * t)
        s2, c2 = math.sin(2 * W * t), math.cos(2 * W * t)
        xy = np.array([self.center[0] + a * s1, self.center[1] + 0.5 * a * s2])
        dx, dy = a * W * c1, a * W * c2
        ddx, ddy = -a * W * W * s1, -2.0 * a * W * W * s2
        v2 = dx * dx + dy * dy
        return PathSample(xy, np.array([dx, dy]), math.atan2(dy, dx), (dx * ddy - dy * ddx) / v2)


@dataclass(frozen=True)
class Waypoints:
    """Timed waypoints ``[(t, x, y), ...]`` with strictly increasing t, linear in between.

    The heading is the current segment's while it moves.  While the leader stands (a
    segment with two equal points, before the first point, after the last) it keeps the
    heading it had when it stopped (the first moving segment's before it has moved), as a
    real ground vehicle does; until roa11 a stopped leader had heading 0 (north), so a
    stop on a leg that was not northbound turned it by up to 180° in no time.  With
    ``turn_rate`` ω > 0 (rad/s, ``leader.path.turn_rate_rad_s``) it turns in place during
    each stop toward the heading of its next leg, at ω from the start of the stop, by the
    shorter way (what a skid-steer robot does); with ω = 0 it takes the next leg's
    heading when it sets off.
    """

    points: tuple
    turn_rate: float = 0.0  # rad/s; 0: hold the last heading while stopped

    def _moving(self, i: int):
        """The heading of segment i if it moves, else None."""
        (t0, x0, y0), (t1, x1, y1) = self.points[i], self.points[i + 1]
        return math.atan2(y1 - y0, x1 - x0) if (x1 != x0 or y1 != y0) else None

    def _stopped_heading(self, i: int, tau: float):
        """(ψ, ψ̇) while standing in segment i (−1: before the first point, n−1: after the
        last), ``tau`` s after the stop began (inf if unknown)."""
        n = len(self.points) - 1
        before = next((h for k in range(min(i, n) - 1, -1, -1)
                       if (h := self._moving(k)) is not None), None)
        after = next((h for k in range(max(i + 1, 0), n) if (h := self._moving(k)) is not None),
                     None)
        if before is None:
            return (after if after is not None else 0.0), 0.0
        if after is None or self.turn_rate <= 0.0 or i < 0:
            return before, 0.0
        d = math.remainder(after - before, 2.0 * math.pi)
        turned = self.turn_rate * tau
        if turned >= abs(d):
            return before + d, 0.0
        return before + math.copysign(turned, d), math.copysign(self.turn_rate, d)

    def __call__(self, t: float) -> PathSample:
        P = self.points
        if t <= P[0][0]:
            h, _ = self._stopped_heading(-1, math.inf)
            return PathSample(np.array(P[0][1:3], float), np.zeros(2), h, 0.0)
        if t >= P[-1][0]:
            h, _ = self._stopped_heading(len(P) - 1, math.inf)
            return PathSample(np.array(P[-1][1:3], float), np.zeros(2), h, 0.0)
        i = max(k for k in range(len(P) - 1) if P[k][0] <= t)
        (t0, x0, y0), (t1, x1, y1) = P[i], P[i + 1]
        vx, vy = (x1 - x0) / (t1 - t0), (y1 - y0) / (t1 - t0)
        f = (t - t0) / (t1 - t0)
        xy = np.array([x0 + f * (x1 - x0), y0 + f * (y1 - y0)])
        h = self._moving(i)
        if h is None:
            h, rate = self._stopped_heading(i, t - t0)
            return PathSample(xy, np.zeros(2), h, rate)
        return PathSample(xy, np.array([vx, vy]), h, 0.0)


class Delayed:
    """A path that waits ``delay`` s at its t = 0 pose (at rest) before it starts."""

    def __init__(self, path, delay: float):
        self.inner, self.delay = path, float(delay)

    def __call__(self, t: float) -> PathSample:
        if t >= self.delay:
            return self.inner(t - self.delay)
        s = self.inner(0.0)
        return PathSample(s.xy, np.zeros(2), s.heading, 0.0)


def make_path(cfg) -> object:
    """Build a path from a :class:`vtrack.config.schema.LeaderPath` section."""
    path = _make_path(cfg)
    return Delayed(path, cfg.start_delay_s) if cfg.start_delay_s > 0 else path


def _make_path(cfg) -> object:
    if cfg.kind == "circle":
        return Circle(tuple(cfg.center_m), cfg.radius_m, cfg.speed_m_s, cfg.start_angle_rad,
                      cfg.clockwise)
    if cfg.kind == "line":
        return Line(tuple(cfg.center_m), cfg.heading_rad, cfg.speed_m_s)
    if cfg.kind == "figure-eight":
        return FigureEight(tuple(cfg.center_m), cfg.radius_m, cfg.period_s)
    if cfg.kind == "waypoints":
        return Waypoints(tuple(tuple(p) for p in cfg.waypoints), cfg.turn_rate_rad_s)
    raise ValueError(f"unknown path kind {cfg.kind!r}")

"""The companion's per-tick code on plain floats computes what its NumPy forms computed,
bit for bit (issue 12: a cheaper control thread, the same commands).

The reference forms are the earlier implementations, kept here verbatim.  The flight
itself is checked by ``bench/companion_core.py`` (a recorded log replayed, every command
byte for byte) and tests/test_sitl_run.py's repeat run.
"""

import itertools
import json
import math
import struct

import numpy as np

from vtrack.companion.commands import gimbal_rate_msg, pan_tilt_of_quaternion
from vtrack.companion.core import _tick_json
from vtrack.companion.estimator.relative_pose import (RelativePoseEstimator, Telemetry,
                                                      propagate)
from vtrack.geometry.mavlink_gimbal import gimbal_quaternion, pan_tilt_from_quaternion
from vtrack.geometry.pantilt import J_c
from vtrack.geometry.so3 import exp_so3
from vtrack.wire.mav import Codec, Parser, mavlink

_SPECIAL = [0.0, -0.0, 1e-300, -1e-300, 1e-12, 0.3, -0.3, 1.5, -1.5, 3.0, -3.0, 7.0, -7.0]


def _bits(*xs) -> bytes:
    return struct.pack(f"<{len(xs)}d", *xs)


def _gimbal_rate_numpy(sysid, pan, pan_rate, tilt_rate, max_rate=3.0):
    pr = max(-max_rate, min(max_rate, float(pan_rate)))
    tr = max(-max_rate, min(max_rate, float(tilt_rate)))
    w = J_c(pan) @ np.array([pr, tr])
    return mavlink.MAVLink_gimbal_manager_set_attitude_message(
        sysid, 1, 0, 0, [math.nan] * 4, float(w[0]), float(w[1]), float(w[2]))


def test_gimbal_rate_on_floats_is_the_numpy_product_bit_for_bit():
    rng = np.random.default_rng(3)
    pans = [0.0, -0.0, 0.2, -0.2, 1.45, -1.45, math.pi / 2] + list(rng.uniform(-1.5, 1.5, 40))
    rates = _SPECIAL + list(rng.normal(size=20))
    n = 0
    for pan, pr, tr in itertools.product(pans, rates, rates):
        a, b = gimbal_rate_msg(1, pan, pr, tr), _gimbal_rate_numpy(1, pan, pr, tr)
        fa = (a.angular_velocity_x, a.angular_velocity_y, a.angular_velocity_z)
        fb = (b.angular_velocity_x, b.angular_velocity_y, b.angular_velocity_z)
        assert _bits(*fa) == _bits(*fb), (pan, pr, tr, fa, fb)
        n += 1
    assert n > 10000
    # and on the wire, as the companion packs them
    ca, cb = Codec(1, 191), Codec(1, 191)
    for pan, pr, tr in [(0.3, 0.1, -0.2), (-1.2, 0.0, -0.0), (0.0, -0.0, 0.0)]:
        assert ca.pack(gimbal_rate_msg(1, pan, pr, tr)) == cb.pack(_gimbal_rate_numpy(1, pan, pr, tr))


def test_pan_tilt_on_floats_is_the_geometry_form_bit_for_bit():
    vals = [0.0, -0.0, 0.5, -0.5, 1.0, -1.0, math.sqrt(0.5), -math.sqrt(0.5), 1e-9]
    qs = [q for q in itertools.product(vals, repeat=4) if sum(v * v for v in q) > 0]
    rng = np.random.default_rng(5)
    qs += [list(gimbal_quaternion(p, t)) for p, t in itertools.product(
        [0.0, -0.0, 0.1, -0.1, 1.0, -1.45, 1.45], repeat=2)]
    qs += [list(gimbal_quaternion(*rng.uniform(-1.5, 1.5, 2))) for _ in range(3000)]
    qs += [list(rng.normal(size=4)) for _ in range(3000)]
    for q in qs:
        assert _bits(*pan_tilt_of_quaternion(q)) == _bits(*pan_tilt_from_quaternion(q)), q


def test_tick_log_line_is_json_dumps():
    for d in ({"step": 0, "t_ns": 0, "frames": 0},
              {"step": 12, "t_ns": 48000000, "frames": 2, "pipelined": True},
              {"step": 12, "t_ns": 48000000, "frames": 2, "telemetry": True},
              {"step": 2 ** 62, "t_ns": 10 ** 18, "frames": 9, "pipelined": True,
               "telemetry": True}):
        assert _tick_json(d) == json.dumps(d, separators=(",", ":")).encode()
    # anything else is left to the recorder's json.dumps (the dict itself comes back)
    for d in ({"step": 1, "t_ns": 4}, {"t_ns": 4, "step": 1, "frames": 0},
              {"step": True, "t_ns": 4, "frames": 0}, {"step": 1, "t_ns": 4.0, "frames": 0},
              {"step": 1, "t_ns": 4, "frames": 0, "pipelined": False},
              {"step": 1, "t_ns": 4, "frames": 0, "extra": 1}):
        assert _tick_json(d) is d


def _propagate_numpy_tail(R_bar, xbar_h, tel, dt, d_star, w_extra=None, x_extra=None):
    """propagate as it was: the same closed form, its last steps on NumPy vectors."""
    cp, sp = math.cos(tel.pan), math.sin(tel.pan)
    ct, st = math.cos(tel.tilt), math.sin(tel.tilt)
    w0, w1, w2 = (float(c) for c in tel.w)
    v0, v1, v2 = (float(c) for c in tel.v)
    W0, W1, W2 = w0 + tel.pan_rate, w1 + cp * tel.tilt_rate, w2 + sp * tel.tilt_rate
    c0 = ct * W0 + sp * st * W1 - cp * st * W2
    c1 = cp * W1 + sp * W2
    c2 = st * W0 - sp * ct * W1 + cp * ct * W2
    a0, a1, a2 = -c0 * dt, -c1 * dt, -c2 * dt
    th2 = a0 * a0 + a1 * a1 + a2 * a2
    if th2 < 1e-12:
        A, B, C = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0, 1.0 / 6.0 - th2 / 120.0
    else:
        th = math.sqrt(th2)
        sn, cs = math.sin(th), math.cos(th)
        A, B, C = sn / th, (1.0 - cs) / th2, (th - sn) / (th2 * th)
    E = ((1.0 - B * (a1 * a1 + a2 * a2), -A * a2 + B * a0 * a1, A * a1 + B * a0 * a2),
         (A * a2 + B * a0 * a1, 1.0 - B * (a0 * a0 + a2 * a2), -A * a0 + B * a1 * a2),
         (-A * a1 + B * a0 * a2, A * a0 + B * a1 * a2, 1.0 - B * (a0 * a0 + a1 * a1)))
    k = -1.0 / d_star
    b0 = k * (ct * v0 + sp * st * v1 - cp * st * v2)
    b1 = k * (cp * v1 + sp * v2)
    b2 = k * (st * v0 - sp * ct * v1 + cp * ct * v2)
    q0, q1, q2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    r0, r1, r2 = a1 * q2 - a2 * q1, a2 * q0 - a0 * q2, a0 * q1 - a1 * q0
    j0, j1, j2 = b0 + B * q0 + C * r0, b1 + B * q1 + C * r1, b2 + B * q2 + C * r2
    x0, x1, x2 = (float(c) for c in xbar_h)
    xn = [E[i][0] * x0 + E[i][1] * x1 + E[i][2] * x2 + dt * (j0, j1, j2)[i] for i in range(3)]
    R = np.array(E) @ R_bar
    if w_extra is not None:
        R = exp_so3(w_extra) @ R
    x = np.array(xn)
    if x_extra is not None:
        x = x + x_extra
    return R, x


def _prop_numpy(est, R_bar, xbar_h, tel, dt, t0):
    """RelativePoseEstimator._prop as it was (drift and correction shares on NumPy)."""
    wd, xd = est.w_drift * dt, est.x_drift * dt
    if est._spread is not None:
        t_end, wr, xr = est._spread
        f = max(0.0, min(t0 + dt, t_end) - t0)
        wd, xd = wd + wr * f, xd + xr * f
    if not (wd.any() or xd.any()):
        return _propagate_numpy_tail(R_bar, xbar_h, tel, dt, est.d_star)
    return _propagate_numpy_tail(R_bar, xbar_h, tel, dt, est.d_star, wd, xd)


def test_estimator_propagation_on_floats_is_the_numpy_form_bit_for_bit():
    rng = np.random.default_rng(11)
    for i in range(3000):
        R = exp_so3(rng.normal(size=3) * 0.3)
        x = rng.normal(size=3) * 0.2
        tel = Telemetry(0.0, rng.normal(size=3), rng.normal(size=3) * 0.5,
                        *rng.uniform(-1.4, 1.4, 2), *rng.normal(size=2) * 0.3)
        dt = [0.004, 0.001, 1e-7, 0.0333][i % 4]
        est = RelativePoseEstimator(10.0, gain=0.04, drift_gain=0.005, spread_s=0.0667)
        if i % 3:
            est.w_drift = rng.normal(size=3) * 1e-3
            est.x_drift = rng.normal(size=3) * 1e-3
        if i % 5 == 0:
            est.w_drift, est.x_drift = np.zeros(3), np.array([0.0, -0.0, 0.0])
        if i % 2:
            est._spread = (0.002 * (i % 7), rng.normal(size=3) * 0.01, rng.normal(size=3) * 0.01)
        a = est._prop(R, x, tel, dt, 0.0)
        b = _prop_numpy(est, R, x, tel, dt, 0.0)
        assert a[0].tobytes() == b[0].tobytes() and a[1].tobytes() == b[1].tobytes(), i
        c = propagate(R, x, tel, dt, 10.0)
        d = _propagate_numpy_tail(R, x, tel, dt, 10.0)
        assert c[0].tobytes() == d[0].tobytes() and c[1].tobytes() == d[1].tobytes(), i


def test_the_attitude_is_made_when_read_and_the_law_gets_it_when_it_needs_it():
    """ODOMETRY's quaternion becomes R_I^F only when read (the same function, later), and
    the leader-follow law is handed it only with a feed-forward or gravity feed-forward."""
    import dataclasses

    from vtrack import config as scenario
    from vtrack.companion.config import CompanionConfig
    from vtrack.companion.core import Companion
    from vtrack.geometry.mavlink_gimbal import R_from_quat
    from vtrack.wire.mav import Codec

    sc = scenario.load("leader-follow")
    comp = Companion(sc, None, CompanionConfig.from_scenario(sc))
    assert comp.att is None
    q = [0.9, 0.1, -0.2, 0.3]
    odo = mavlink.MAVLink_odometry_message(
        4000, 1, 12, 1.0, 2.0, 3.0, q, 0.5, -0.25, 0.125, 0.01, 0.02, 0.03, [math.nan] * 21,
        [math.nan] * 21, 0, 0, 100)
    pkt = Codec(1, 1).pack(odo)
    comp.feed_mavlink(pkt)
    assert comp._att is None and comp.odo is not None  # not made yet
    (seen,) = Parser().feed(pkt)  # the quaternion as the wire carries it (float32)
    assert comp.att.tobytes() == R_from_quat(seen.q).tobytes()
    assert not np.allclose(comp.att, np.eye(3))
    assert comp.att is comp.att  # made once
    g = comp.g
    assert comp.mission.law_needs_attitude(g) is False  # the default leader-follow law
    assert comp.mission.law_needs_attitude(dataclasses.replace(g, gravity_feedforward=True))
    comp.mission.ff = object()  # a feed-forward session reads it
    assert comp.mission.law_needs_attitude(g)

"""The vehicle's per-step code on plain floats computes the numbers its NumPy and
list-comprehension forms computed, bit for bit (issue 12: cheaper steps, same flights).

The reference forms below are the earlier implementations, kept here verbatim: RK4 of
(1)-(4) with list comprehensions, the rate loop (58) on NumPy 3-vectors, the position
loop's attitude error by ``sum`` over a 3×3 product.
"""

import math

import numpy as np

from vtrack.geometry.so3 import orthonormalize, rpy_to_R, vnorm
from vtrack.vehicle.flight_control.control import (PositionGains, RateController,
                                                   position_control)
from vtrack.vehicle.physics.quadrotor import (QuadParams, QuadState, _rhs, saturate,
                                              saturate4, step, step_saturated)


def _rk4_listwise(s, u1, tau, dt, p):
    u1, tau = saturate(u1, tau, p)
    t0, t1, t2 = float(tau[0]), float(tau[1]), float(tau[2])
    J = p.inertia
    c = (p.mass, p.gravity, p.force_disturbance_gain, p.torque_disturbance_gain,
         float(J[0]), float(J[1]), float(J[2]))
    x, v, r, w = s.x.tolist(), s.v.tolist(), s.R.ravel().tolist(), s.w.tolist()
    h = 0.5 * dt
    k1 = _rhs(*v, r, *w, u1, t0, t1, t2, c)
    k2 = _rhs(*[v[i] + h * k1[1][i] for i in range(3)], [r[i] + h * k1[2][i] for i in range(9)],
              *[w[i] + h * k1[3][i] for i in range(3)], u1, t0, t1, t2, c)
    k3 = _rhs(*[v[i] + h * k2[1][i] for i in range(3)], [r[i] + h * k2[2][i] for i in range(9)],
              *[w[i] + h * k2[3][i] for i in range(3)], u1, t0, t1, t2, c)
    k4 = _rhs(*[v[i] + dt * k3[1][i] for i in range(3)], [r[i] + dt * k3[2][i] for i in range(9)],
              *[w[i] + dt * k3[3][i] for i in range(3)], u1, t0, t1, t2, c)
    e = dt / 6.0

    def comb(j, y, n):
        a, b, cc, d = k1[j], k2[j], k3[j], k4[j]
        return [y[i] + e * (a[i] + 2.0 * (b[i] + cc[i]) + d[i]) for i in range(n)]

    R = orthonormalize(np.array(comb(2, r, 9)).reshape(3, 3))
    return QuadState(np.array(comb(0, x, 3)), np.array(comb(1, v, 3)), R, np.array(comb(3, w, 3)))


class _RateNumpy:
    """(58) less the cross term on NumPy 3-vectors, as RateController.torque was."""

    def __init__(self, inertia, k_eta=100.0, eps2=0.1, gv=0.1, gw=0.1, ref_tau=0.0053):
        self.M = np.asarray(inertia, dtype=float)
        self.k_eta, self.eps2, self.gv, self.gw, self.ref_tau = k_eta, eps2, gv, gw, ref_tau
        self._ref = None

    def torque(self, w_n, w, v, dt):
        w_n = np.asarray(w_n, dtype=float)
        if self._ref is None or self.ref_tau <= 0.0:
            self._ref = w_n.copy()
            wdot_r = np.zeros(3)
            eta = w_n - w
        else:
            eta = self._ref - w
            a = 1.0 - math.exp(-dt / self.ref_tau)
            wdot_r = (w_n - self._ref) * (a / dt)
            self._ref = self._ref + (w_n - self._ref) * a
        zeta2 = self.gv * float(np.linalg.norm(v)) + self.gw * float(np.linalg.norm(w))
        Mw = self.M * w
        SwMw = np.array([w[1] * Mw[2] - w[2] * Mw[1], w[2] * Mw[0] - w[0] * Mw[2],
                         w[0] * Mw[1] - w[1] * Mw[0]])
        return self.M * wdot_r + SwMw + self.k_eta * eta + eta * (zeta2 ** 2 / self.eps2)


def _attitude_rates_sum_form(R_I_F, b1, b2, b3, g):
    r = [[float(R_I_F[i][j]) for j in range(3)] for i in range(3)]
    d = (b1, b2, b3)
    M = [[sum(d[i][k] * r[k][j] for k in range(3)) for j in range(3)] for i in range(3)]
    e = (0.5 * (M[2][1] - M[1][2]), 0.5 * (M[0][2] - M[2][0]), 0.5 * (M[1][0] - M[0][1]))
    return np.array([max(-g.max_rate, min(g.max_rate, -g.k_att * c)) for c in e])


def _random_state(rng):
    return QuadState(rng.normal(size=3) * 5, rng.normal(size=3), rpy_to_R(rng.uniform(-1, 1, 3)),
                     rng.normal(size=3))


def test_unrolled_rk4_is_the_listwise_rk4_bit_for_bit():
    rng = np.random.default_rng(12)
    for p in (QuadParams(), QuadParams(force_disturbance_gain=0.0, torque_disturbance_gain=0.0)):
        for dt in (0.001, 0.002, 0.004):
            s = _random_state(rng)
            for _ in range(200):  # a trajectory: the rounding of each step feeds the next
                u1, tau = -rng.uniform(0, 25), rng.uniform(-6, 6, 3)
                a, b = step(s, u1, tau, dt, p), _rk4_listwise(s, u1, tau, dt, p)
                u1s, taus = saturate(u1, tau, p)
                c = step_saturated(s, u1s, *taus.tolist(), dt, p)
                for f in ("x", "v", "R", "w"):
                    # bytes: a zero's sign too
                    assert getattr(a, f).tobytes() == getattr(b, f).tobytes(), (f, dt)
                    assert getattr(c, f).tobytes() == getattr(b, f).tobytes(), (f, dt)
                s = a


def test_rate_loop_on_floats_is_the_numpy_form_bit_for_bit():
    rng = np.random.default_rng(7)
    for ref_tau in (1.0 / (2 * math.pi * 30.0), 0.0):
        fast, ref = RateController((0.4, 0.4, 0.6), ref_tau=ref_tau), \
            _RateNumpy((0.4, 0.4, 0.6), ref_tau=ref_tau)
        for i in range(500):
            if i % 4 == 0:  # a setpoint held over 4 steps, as offboard at 250 Hz
                w_n = rng.normal(size=3)
            w, v = rng.normal(size=3), rng.normal(size=3) * 3
            a, b = fast.torque(w_n, w, v, 0.001), ref.torque(w_n, w, v, 0.001)
            assert isinstance(a, np.ndarray) and a.shape == (3,)
            assert a.tobytes() == b.tobytes(), (i, a, b)


def test_rate_loop_torque3_is_torque_bit_for_bit():
    # the vehicle's path (floats in, floats out) against the array form, one trajectory
    rng = np.random.default_rng(8)
    arr, flt = RateController((0.4, 0.4, 0.6)), RateController((0.4, 0.4, 0.6))
    for i in range(2000):
        if i % 4 == 0:
            w_n = rng.normal(size=3) * rng.choice([1e-3, 1.0, 10.0])
        w, v = rng.normal(size=3), rng.normal(size=3) * rng.choice([1e-4, 1.0, 30.0])
        a = arr.torque(w_n, w, v, 0.001)
        b = flt.torque3(*w_n.tolist(), *w.tolist(), *v.tolist(), 0.001)
        assert a.tobytes() == np.array(b).tobytes(), (i, a, b)


def test_norm_of_a_3_vector_on_floats_is_vnorm_bit_for_bit():
    # RateController.torque3's (76) sums x·x in order; vnorm (and np.linalg.norm) use
    # OpenBLAS's ddot: for 3 elements a plain loop, no fused multiply-add.  Should a
    # BLAS ever sum otherwise, this fails (and torque3 must go back to vnorm)
    rng = np.random.default_rng(9)
    for _ in range(20000):
        v = rng.normal(size=3) * 10.0 ** rng.uniform(-8, 8, size=3)
        x0, x1, x2 = v.tolist()
        assert math.sqrt(x0 * x0 + x1 * x1 + x2 * x2) == vnorm(v) == float(np.linalg.norm(v))


def test_saturate4_is_saturate():
    rng = np.random.default_rng(10)
    p = QuadParams()
    for _ in range(2000):
        u1, tau = rng.uniform(-30, 5), rng.uniform(-8, 8, 3)
        a_u1, a_tau = saturate(u1, tau, p)
        b = saturate4(u1, *tau.tolist(), p)
        assert (a_u1, *a_tau.tolist()) == b
        assert np.array(b[1:]).tobytes() == a_tau.tobytes()


def test_position_loop_attitude_error_is_the_sum_form_bit_for_bit():
    rng = np.random.default_rng(5)
    g = PositionGains()
    for _ in range(300):
        s = _random_state(rng)
        x_sp, v_sp, yaw = rng.normal(size=3) * 4, rng.normal(size=3), rng.uniform(-3, 3)
        v_I = s.R @ s.v
        u1, w_n = position_control(s.x, v_I, s.R, x_sp, v_sp, yaw, 0.6, 9.81, 20.0, g)
        assert -20.0 <= u1 <= 0.0
        # the desired axes as position_control builds them, then the old products
        import vtrack.vehicle.flight_control.control as C
        ex, ey, ez = (float(x_sp[i]) - float(s.x[i]) for i in range(3))
        kxy, kz = g.kp_xy / g.kd_xy, g.kp_z / g.kd_z
        vx, vy = kxy * ex, kxy * ey
        n = math.hypot(vx, vy)
        if n > g.max_speed_xy:
            vx, vy = vx * g.max_speed_xy / n, vy * g.max_speed_xy / n
        vz = max(-g.max_speed_z, min(g.max_speed_z, kz * ez))
        ax = g.kd_xy * (float(v_sp[0]) + vx - float(v_I[0]))
        ay = g.kd_xy * (float(v_sp[1]) + vy - float(v_I[1]))
        az = max(9.81 - g.kd_z * (float(v_sp[2]) + vz - float(v_I[2])), 0.2 * 9.81)
        ah, amax = math.hypot(ax, ay), az * math.tan(g.max_tilt)
        if ah > amax:
            ax, ay = ax * amax / ah, ay * amax / ah
        fx, fy, fz = 0.6 * ax, 0.6 * ay, -0.6 * az
        fn = math.sqrt(fx * fx + fy * fy + fz * fz)
        b3 = (-fx / fn, -fy / fn, -fz / fn)
        b2 = C._cross(b3, (math.cos(yaw), math.sin(yaw), 0.0))
        nb2 = math.sqrt(b2[0] ** 2 + b2[1] ** 2 + b2[2] ** 2)
        b2 = (b2[0] / nb2, b2[1] / nb2, b2[2] / nb2)
        b1 = C._cross(b2, b3)
        assert np.array_equal(w_n, _attitude_rates_sum_form(s.R, b1, b2, b3, g))


_EDGES = (0.0, -0.0, 1e-300, -1e-300, math.pi / 2, -math.pi / 2, math.pi, -math.pi)


def _angle(rng, lo=-3.0, hi=3.0):
    # a third of the draws an edge: zeros of either sign, where a product's sign shows
    return float(rng.choice(_EDGES)) if rng.random() < 0.3 else float(rng.uniform(lo, hi))


def test_gimbal_status_on_floats_is_the_numpy_form_bit_for_bit():
    # GIMBAL_DEVICE_ATTITUDE_STATUS at 250 Hz: the quaternion of R_F_C R_C_G and ω_FC^F
    # = J_c [θ̇_p, θ̇_t], as bytes (a −0.0 packs differently from +0.0)
    import struct

    from vtrack.geometry.mavlink_gimbal import gimbal_quaternion, gimbal_quaternion4
    from vtrack.vehicle.physics.gimbal import GimbalState

    rng = np.random.default_rng(11)
    for _ in range(20000):
        pan, tilt = _angle(rng), _angle(rng)
        a, b = gimbal_quaternion(pan, tilt), gimbal_quaternion4(pan, tilt)
        assert a.tobytes() == struct.pack("<4d", *b), (pan, tilt, a, b)
        g = GimbalState(pan, tilt, _angle(rng, -1, 1), _angle(rng, -1, 1))
        assert g.omega_FC_F.tobytes() == struct.pack("<3d", *g.omega_FC_F3()), g


def test_attitude_quaternion_on_floats_is_quat_from_R_bit_for_bit():
    import struct

    from vtrack.geometry.mavlink_gimbal import quat_from_R4

    rng = np.random.default_rng(12)
    for i in range(20000):
        R = rpy_to_R([_angle(rng), _angle(rng, -1.5, 1.5), _angle(rng)])
        if i % 3 == 0:  # every branch of the trace test: near-π turns
            R = R @ np.diag(rng.choice([[1, -1, -1], [-1, 1, -1], [-1, -1, 1]]).astype(float))
        r = R.ravel().tolist()
        # the array form as it was: the branches on NumPy floats, then q / vnorm(q)
        q = np.array(_quat_reference(*r))
        q /= vnorm(q)
        q = q if q[0] >= 0 else -q
        assert q.tobytes() == struct.pack("<4d", *quat_from_R4(*r)), (R, q)


def _quat_reference(r00, r01, r02, r10, r11, r12, r20, r21, r22):
    tr = r00 + r11 + r22
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        return [0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s]
    if r00 > r11 and r00 > r22:
        s = math.sqrt(1.0 + r00 - r11 - r22) * 2
        return [(r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s]
    if r11 > r22:
        s = math.sqrt(1.0 + r11 - r00 - r22) * 2
        return [(r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s]
    s = math.sqrt(1.0 + r22 - r00 - r11) * 2
    return [(r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s]

import math

import numpy as np

from vtrack.geometry.so3 import R_to_rpy, exp_so3, log_so3, rpy_to_R, skew, vee


def test_exp_log_round_trip_including_near_zero_and_near_pi():
    rng = np.random.default_rng(0)
    axes = rng.normal(size=(40, 3))
    axes /= np.linalg.norm(axes, axis=1)[:, None]
    for ax, ang in zip(axes, np.concatenate([rng.uniform(0, 3.1, 30), [1e-9, 1e-7, 0.0,
                                             math.pi - 1e-6, math.pi - 1e-3, 3.14159,
                                             2e-5, 1e-5, 0.5, 1.0]])):
        w = ax * ang
        R = exp_so3(w)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(log_so3(R), w, atol=2e-6 if ang > 3.1 else 1e-9)


def test_skew_vee_and_rpy():
    w = np.array([0.3, -1.0, 2.0])
    np.testing.assert_allclose(skew(w) @ [1.0, 2.0, 3.0], np.cross(w, [1.0, 2.0, 3.0]))
    np.testing.assert_allclose(vee(skew(w)), w)
    rpy = np.array([0.01, 0.01, 1.57])
    np.testing.assert_allclose(R_to_rpy(rpy_to_R(rpy)), rpy, atol=1e-12)
    # yaw rotates body x (forward) from north towards east
    np.testing.assert_allclose(rpy_to_R([0, 0, math.pi / 2]) @ [1.0, 0, 0], [0, 1.0, 0],
                               atol=1e-15)


def test_vnorm_is_np_linalg_norm_bit_for_bit():
    """vnorm keeps the GIL but must compute what np.linalg.norm does, to the last bit
    (the lockstep runs' digits depend on it: the rate loop (76), L_ω (26), quat_from_R)."""
    from vtrack.geometry.so3 import vnorm

    rng = np.random.default_rng(7)
    for scale in (1e-12, 1e-3, 1.0, 1e3, 1e12):
        for v in rng.standard_normal((20000, 3)) * scale:
            assert vnorm(v) == float(np.linalg.norm(v))
    q = rng.standard_normal((2000, 4))
    assert all(vnorm(x) == float(np.linalg.norm(x)) for x in q)

"""Posterior CRLB (Tichavsky et al. 1998) for the CV range-only tracker (Sec. VI-A).

References:
- closed form for one scan of K anchors evenly spaced on a circle of horizontal
  radius r around the target, vertical offset dz, d = sqrt(r^2 + dz^2):
  sum_j h_j h_j^T restricted to (x, y) is (r/d)^2 (K/2) I_2 for K >= 3, so
  J_pos = w K r^2 / (2 d^2) I_2 and the position bound P_xx + P_yy is
      Gaussian:   4 sigma_n^2 d^2 / (K r^2)
      log-normal: 4 sigma_ln^2 d^4 / (K r^2)    (w = 1 / (sigma_ln^2 d^2));
- for dynamics linear in the state, the PCRLB recursion equals the Kalman
  covariance (Riccati) recursion of the model linearised along the true
  trajectory; the test runs its own KF (Joseph form) with F, Q written out and
  H from complex-step derivatives of the range, with or without a prediction
  before the first scan (the Tracker predicts on every step, the first with
  dt = 0);
- the default prior in closed form: a uniform box's variances w^2 / 12, and
  with the first prediction those plus Q's diagonal.
"""

from __future__ import annotations

import numpy as np
import pytest

from blepos.core.crlb import CRLBResult, efficiency_pct, measurement_information, pcrlb, range_jacobian


def circle_anchors(K, r, dz, centre=(0.0, 0.0), phase=0.3):
    th = phase + 2 * np.pi * np.arange(K) / K
    return np.column_stack([centre[0] + r * np.cos(th), centre[1] + r * np.sin(th), np.full(K, dz)])


J0_NO_POSITION_PRIOR = np.diag([0.0, 1.0, 0.0, 1.0])


@pytest.mark.parametrize("K", [3, 4, 6, 9])
@pytest.mark.parametrize("r, dz", [(2.0, 0.0), (5.0, 1.5), (1.0, 2.0)])
def test_single_scan_closed_form_gaussian(K, r, dz):
    anchors = circle_anchors(K, r, dz)
    res = pcrlb(np.zeros((1, 2)), 1.0, anchors, J0=J0_NO_POSITION_PRIOR, sigma_n_m=3.0)
    d2 = r**2 + dz**2
    assert res.pos_var_m2[0] == pytest.approx(4 * 3.0**2 * d2 / (K * r**2), rel=1e-10)
    assert res.P[0, 0, 0] == pytest.approx(res.P[0, 2, 2], rel=1e-10)  # isotropic
    assert res.sqrt_crlb_m == pytest.approx(np.sqrt(res.pos_var_m2[0]))


@pytest.mark.parametrize("K", [3, 4, 8])
@pytest.mark.parametrize("r, dz", [(2.0, 0.0), (5.0, 1.5)])
def test_single_scan_closed_form_lognormal(K, r, dz):
    anchors = circle_anchors(K, r, dz)
    res = pcrlb(np.zeros((1, 2)), 1.0, anchors, J0=J0_NO_POSITION_PRIOR, likelihood="lognormal", sigma_ln=0.4)
    d2 = r**2 + dz**2
    assert res.pos_var_m2[0] == pytest.approx(4 * 0.4**2 * d2**2 / (K * r**2), rel=1e-10)


def test_four_anchor_square_is_sigma_squared():
    # K = 4 at equal distance in the receiver's plane: bound = 4 sigma^2 / 4 = sigma^2
    anchors = np.array([[4.0, 0, 1.2], [-4.0, 0, 1.2], [0, 4.0, 1.2], [0, -4.0, 1.2]])
    res = pcrlb(np.zeros((1, 2)), 1.0, anchors, J0=J0_NO_POSITION_PRIOR, receiver_height_m=1.2, sigma_n_m=3.0)
    assert res.pos_var_m2[0] == pytest.approx(9.0, rel=1e-12)
    np.testing.assert_allclose(res.P[0][np.ix_([0, 2], [0, 2])], np.diag([4.5, 4.5]), rtol=1e-12)


def test_range_jacobian_matches_finite_differences(rng):
    anchors = rng.uniform(-5, 5, (6, 3))
    xy = rng.uniform(-5, 5, 2)
    H, d = range_jacobian(xy, anchors, receiver_height_m=0.8)
    H_fd, d_ref = numeric_range_jacobian(xy, anchors, 0.8)
    np.testing.assert_allclose(d, d_ref, rtol=1e-12)
    np.testing.assert_allclose(H, H_fd, rtol=1e-12, atol=1e-15)


def numeric_range_jacobian(xy, anchors, h_m, step=1e-20):
    """Complex-step derivative of the 3-D ranges (Squire and Trapp 1998): exact to round-off."""

    def ranges(p):
        q = np.array([p[0], p[1], h_m], dtype=complex)
        return np.sqrt(np.sum((q[None, :] - anchors) ** 2, axis=1))

    H = np.zeros((anchors.shape[0], 4))
    for col, i in ((0, 0), (2, 1)):  # state [x, vx, y, vy]: ranges depend on x, y only
        e = np.zeros(2, dtype=complex)
        e[i] = 1j * step
        H[:, col] = ranges(xy + e).imag / step
    return H, ranges(xy).real


def kalman_covariances(true_xy, dt, anchors, heard, h_m, J0, var_fn, su, sv, predict_first=False):
    """Independent covariance recursion of the linearised KF (Joseph form); predict_first: a prediction
    with dt = 0 before the first scan too."""
    Q = np.diag([su**2, sv**2, su**2, sv**2])
    P = np.linalg.inv(J0)
    out = []
    for k, xy in enumerate(true_xy):
        if k > 0 or predict_first:
            step = dt[k - 1] if k > 0 else 0.0
            F = np.array([[1, step, 0, 0], [0, 1, 0, 0], [0, 0, 1, step], [0, 0, 0, 1]], float)
            P = F @ P @ F.T + Q
        H, d = numeric_range_jacobian(xy, anchors, h_m)
        H, d = H[heard[k]], d[heard[k]]
        if H.shape[0]:
            R = np.diag(var_fn(d))
            S = H @ P @ H.T + R
            G = P @ H.T @ np.linalg.inv(S)
            A = np.eye(4) - G @ H
            P = A @ P @ A.T + G @ R @ G.T
        out.append(P)
    return np.array(out)


@pytest.mark.parametrize("predict_first", [False, True])
@pytest.mark.parametrize("likelihood", ["gaussian", "lognormal"])
def test_recursion_equals_kalman_riccati(rng, likelihood, predict_first):
    M, K = 40, 5
    dt = rng.uniform(0.5, 1.5, M - 1)
    v = rng.normal(0, 0.5, 2)
    true_xy = np.array([1.0, 2.0]) + np.cumsum(np.r_[[0.0], dt])[:, None] * v + rng.normal(0, 0.05, (M, 2))
    anchors = np.column_stack([rng.uniform(-10, 10, (K, 2)), np.full(K, 2.5)])
    heard = rng.random((M, K)) < 0.6
    heard[0] = False  # a step with nothing heard: prediction only
    J0 = np.diag([1 / 25.0, 1.0, 1 / 16.0, 1.0])
    su, sv = 0.1, 0.05
    if likelihood == "gaussian":
        var_fn = lambda d: np.full(d.shape, 3.0**2)  # noqa: E731
    else:
        var_fn = lambda d: 0.4**2 * d**2  # noqa: E731

    res = pcrlb(true_xy, dt, anchors, heard=heard, receiver_height_m=1.0, likelihood=likelihood, J0=J0,
                sigma_u_m=su, sigma_v_mps=sv, predict_first=predict_first)
    P_kf = kalman_covariances(true_xy, dt, anchors, heard, 1.0, J0, var_fn, su, sv, predict_first)
    # information form vs covariance (Joseph) form: agree to round-off relative to each P_k's scale
    scale = np.abs(P_kf).max(axis=(1, 2))[:, None, None]
    assert np.max(np.abs(res.P - P_kf) / scale) < 1e-9
    np.testing.assert_allclose(res.pos_var_m2, P_kf[:, 0, 0] + P_kf[:, 2, 2], rtol=1e-8)
    assert res.sqrt_crlb_m == pytest.approx(np.sqrt(np.mean(res.pos_var_m2)))
    np.testing.assert_array_equal(res.n_heard, heard.sum(axis=1))
    np.testing.assert_allclose(np.einsum("mij,mjk->mik", res.J, res.P), np.broadcast_to(np.eye(4), (M, 4, 4)),
                               atol=1e-8)


def trajectory(M=60, dt=1.0):
    t = np.arange(M) * dt
    return np.column_stack([2.0 + 0.3 * t, 1.0 + 0.1 * t])


def test_more_anchors_lower_bound():
    anchors4 = np.array([[0, 0, 2.5], [20, 0, 2.5], [20, 10, 2.5], [0, 10, 2.5]], float)
    anchors6 = np.vstack([anchors4, [[10, 0, 2.5], [10, 10, 2.5]]])
    xy = trajectory()
    J0 = np.diag([1 / 30.0, 1.0, 1 / 10.0, 1.0])
    r4 = pcrlb(xy, 1.0, anchors4, J0=J0, receiver_height_m=1.0)
    r6 = pcrlb(xy, 1.0, anchors6, J0=J0, receiver_height_m=1.0)
    assert np.all(r6.pos_var_m2 < r4.pos_var_m2)
    assert r6.sqrt_crlb_m < r4.sqrt_crlb_m
    for P4, P6 in zip(r4.P, r6.P):  # Loewner order, not only the trace
        assert np.linalg.eigvalsh(P4 - P6).min() > -1e-12
    # hearing fewer anchors can only raise the bound
    heard = np.ones((60, 6), bool)
    heard[::2, :3] = False
    rh = pcrlb(xy, 1.0, anchors6, J0=J0, heard=heard, receiver_height_m=1.0)
    assert np.all(rh.pos_var_m2 >= r6.pos_var_m2 - 1e-12)


def test_lognormal_bound_grows_with_distance():
    radii = [1.0, 2.0, 4.0, 8.0, 16.0]
    lnb = [pcrlb(np.zeros((1, 2)), 1.0, circle_anchors(4, r, 0.0), J0=J0_NO_POSITION_PRIOR,
                 likelihood="lognormal").pos_var_m2[0] for r in radii]
    gb = [pcrlb(np.zeros((1, 2)), 1.0, circle_anchors(4, r, 0.0), J0=J0_NO_POSITION_PRIOR).pos_var_m2[0]
          for r in radii]
    assert np.all(np.diff(lnb) > 0)
    np.testing.assert_allclose(lnb, 0.4**2 * np.square(radii), rtol=1e-10)  # 4 s^2 r^2 / K with K = 4
    np.testing.assert_allclose(gb, 9.0, rtol=1e-10)  # Gaussian: independent of r in-plane


def test_time_arguments_equivalent(rng):
    xy = trajectory(20)
    anchors = circle_anchors(5, 8.0, 1.5, centre=(5.0, 2.0))
    dt = rng.uniform(0.2, 2.0, 19)
    t = np.r_[3.0, 3.0 + np.cumsum(dt)]
    a = pcrlb(xy, dt, anchors)
    b = pcrlb(xy, t, anchors)
    np.testing.assert_allclose(a.P, b.P, rtol=1e-9)  # cumsum then diff: round-off
    c = pcrlb(xy, 1.0, anchors)
    d = pcrlb(xy, np.ones(19), anchors)
    np.testing.assert_allclose(c.P, d.P, rtol=1e-12)
    with pytest.raises(ValueError):
        pcrlb(xy, np.ones(5), anchors)
    with pytest.raises(ValueError):
        pcrlb(xy, t[::-1], anchors)


def test_default_prior_and_result_shapes():
    xy = trajectory(10)
    anchors = circle_anchors(4, 6.0, 2.0, centre=(4.0, 1.5))
    res = pcrlb(xy, 1.0, anchors, bounds_xy=((0.0, 12.0), (-2.0, 4.0)), prior_sigma_v_mps=0.5,
                receiver_height_m=1.0)
    assert isinstance(res, CRLBResult)
    assert res.P.shape == res.J.shape == (10, 4, 4) and res.pos_var_m2.shape == (10,)
    J_z0 = measurement_information(xy[0], anchors, receiver_height_m=1.0)
    np.testing.assert_allclose(res.J[0] - J_z0, np.diag([12 / 12.0**2, 4.0, 12 / 6.0**2, 4.0]),
                               rtol=1e-12, atol=1e-15)
    for P in res.P:
        np.testing.assert_allclose(P, P.T, atol=1e-14)
        assert np.linalg.eigvalsh(P).min() > 0
    with pytest.raises(ValueError, match="likelihood"):
        pcrlb(xy, 1.0, anchors, likelihood="cauchy")
    with pytest.raises(ValueError, match="heard"):
        pcrlb(xy, 1.0, anchors, heard=np.ones((10, 3), bool))
    with pytest.raises(ValueError, match="positive definite"):
        pcrlb(xy[:1], 1.0, anchors, J0=np.zeros((4, 4)))


def test_default_prior_at_rest_with_the_first_prediction():
    """The Tracker's first cloud: uniform over the bounds, velocity exactly 0, then the first scan's
    prediction (dt = 0) adds Q, so before that scan the covariance is diag(w^2/12 + su^2, sv^2,
    h^2/12 + su^2, sv^2). A zero velocity spread needs that prediction."""
    xy = trajectory(10)
    anchors = circle_anchors(4, 6.0, 2.0, centre=(4.0, 1.5))
    kw = dict(bounds_xy=((0.0, 12.0), (-2.0, 4.0)), receiver_height_m=1.0, sigma_u_m=0.1, sigma_v_mps=0.05)
    res = pcrlb(xy, 1.0, anchors, prior_sigma_v_mps=0.0, predict_first=True, **kw)
    J_z0 = measurement_information(xy[0], anchors, receiver_height_m=1.0)
    prior_var = np.array([12.0**2 / 12 + 0.01, 0.0025, 6.0**2 / 12 + 0.01, 0.0025])
    np.testing.assert_allclose(res.J[0] - J_z0, np.diag(1.0 / prior_var), rtol=1e-12, atol=1e-12)
    # the same prior given as a velocity spread: the information of diag(w^2/12 + su^2, sv0^2 + sv^2, ...)
    moving = pcrlb(xy, 1.0, anchors, prior_sigma_v_mps=0.2, predict_first=True, **kw)
    np.testing.assert_allclose(np.diag(moving.J[0] - J_z0)[[1, 3]], 1.0 / (0.04 + 0.0025), rtol=1e-12)
    assert np.all(res.pos_var_m2 <= moving.pos_var_m2 + 1e-12)  # a velocity known better can only help
    with pytest.raises(ValueError, match="prior_sigma_v_mps"):
        pcrlb(xy, 1.0, anchors, prior_sigma_v_mps=0.0, **kw)


def test_static_target_bound_decreases_with_scans():
    # no motion noise on a static target: information only accumulates
    xy = np.zeros((30, 2))
    anchors = circle_anchors(4, 5.0, 0.0)
    res = pcrlb(xy, 1.0, anchors, sigma_u_m=1e-6, sigma_v_mps=1e-6, J0=np.diag([1e-2, 1e8, 1e-2, 1e8]))
    assert np.all(np.diff(res.pos_var_m2) < 0)
    # ~ sigma^2 / k after k scans of 4 anchors (4 sigma^2 / (4 k))
    assert res.pos_var_m2[-1] == pytest.approx(9.0 / 30, rel=0.02)


def test_efficiency_pct():
    assert efficiency_pct(1.0, 2.0) == 50.0
    with pytest.raises(ValueError):
        efficiency_pct(1.0, 0.0)

"""Whole-trial iLQR refinement (gaitdrake.track.ilqr) against independent references.

- The Gauss-Newton model's gradients equal central differences of the cost.
- With negligible damping, the iLQR step (feed-forward + feedback through the linearised
  dynamics) equals the dense Gauss-Newton step of the stacked least-squares problem, whose
  Jacobian is taken by central differences of double rollouts.
- From perturbed torques and initial state, refinement recovers our own simulator's markers.
"""
import dataclasses

import numpy as np
import pytest

from gaitdrake.body.skeleton import MARKERS
from gaitdrake.errors import ConfigError
from gaitdrake.physics.bridge import Physics
from gaitdrake.track import ilqr as IL
from gaitdrake.track import shooting as TR
from gaitdrake.track.objective import Objective, Scaler

from test_track import pd_motion, perturbed_guess

IDX = np.arange(len(MARKERS))


@pytest.fixture(scope="module")
def physics():
    with Physics(workers=0) as p:
        yield p


@pytest.fixture(scope="module")
def truth(physics):
    return pd_motion(physics, 12)


def _objective(physics, truth, T, fit_scaling=True, u_before=None, offset=0.002):
    config = TR.TrackConfig(w_power=1.0, w_limits=10.0, w_saturation=1.0)
    meas = truth.markers[:T + 1] + offset
    mask = np.ones(meas.shape[:2], bool)
    mask[2, 3] = False
    return Objective(physics.skeleton, config, meas, mask, IDX, Scaler(fit_scaling),
                     u_before=u_before, saturation=True)


def test_model_gradient_matches_central_differences(physics, truth):
    """2 l_z and 2 (l_w + l_z's w-part of the next stage) are ∂cost/∂X and ∂cost/∂W (cost = r·r;
    the scaling is refitted inside the cost, so this also checks the variable projection)."""
    T = 4
    sk = physics.skeleton
    obj = _objective(physics, truth, T, u_before=0.3 * sk.torque_limit)
    rng = np.random.default_rng(1)
    W = np.arctanh(np.clip(truth.u[:T] / sk.torque_limit, -0.9, 0.9)) + 0.1 * rng.standard_normal((T, 15))
    X = truth.x[:T + 1] + 0.01 * rng.standard_normal((T + 1, 42))
    # push one joint past its upper limit so the limit residual is active
    X[2, sk.layout.joint_q[6]] = sk.joint_upper[6] + 0.02
    W[1, 4], W[3, 14] = 6.0, -4.5  # deep in the tanh saturation: the saturation term is active
    lz, _, lw, _, _ = IL.quadratic_model(obj, X, W)
    # cost ~ 30 (cm-scale marker errors): h = 1e-5 keeps the rounding error of the difference
    # (~1e-16 · 30 / h) well below the tolerance
    h = 1e-5
    for k, i in [(1, 0), (2, 5), (2, sk.layout.joint_q[6]), (3, 21 + sk.layout.joint_v[3]), (4, 30)]:
        Xp, Xm = X.copy(), X.copy()
        Xp[k, i] += h
        Xm[k, i] -= h
        fd = (obj.cost(Xp, W) - obj.cost(Xm, W)) / (2 * h)
        assert 2 * lz[k, i] == pytest.approx(fd, rel=1e-5, abs=1e-8), (k, i)
    for k, j in [(0, 0), (1, 4), (2, 7), (3, 14)]:
        Wp, Wm = W.copy(), W.copy()
        Wp[k, j] += h
        Wm[k, j] -= h
        fd = (obj.cost(X, Wp) - obj.cost(X, Wm)) / (2 * h)
        total = lw[k, j] + (lz[k + 1, 42 + j] if k + 1 <= T else 0.0)
        assert 2 * total == pytest.approx(fd, rel=1e-5, abs=1e-8), (k, j)


def _residual_vector(physics, x0, obj, W):
    X, _ = IL.rollout(physics, x0, W)
    return np.concatenate([v.ravel() for v in obj.residuals(X, W).values()])


def test_ilqr_step_equals_dense_gauss_newton_step(physics, truth):
    """For a short horizon the Riccati recursion must reproduce the dense Gauss-Newton step
    −(JᵀJ)⁻¹ Jᵀ r of the stacked residuals over all torques (J by central differences)."""
    T = 4
    sk = physics.skeleton
    obj = _objective(physics, truth, T, fit_scaling=False)
    W = np.arctanh(np.clip(truth.u[:T] / sk.torque_limit, -0.9, 0.9)) + 0.05
    X, _ = IL.rollout(physics, truth.x[0], W)
    r = _residual_vector(physics, truth.x[0], obj, W)
    h = 1e-6
    J = np.empty((r.size, W.size))
    for p in range(W.size):
        Wp, Wm = W.copy().ravel(), W.copy().ravel()
        Wp[p] += h
        Wm[p] -= h
        J[:, p] = (_residual_vector(physics, truth.x[0], obj, Wp.reshape(W.shape))
                   - _residual_vector(physics, truth.x[0], obj, Wm.reshape(W.shape))) / (2 * h)
    dense = -np.linalg.solve(J.T @ J, J.T @ r)
    _, A, Bu = physics.step_jacobians(X[:-1], sk.torque_limit * np.tanh(W))
    Bw = Bu * (sk.torque_limit * (1 - np.tanh(W) ** 2))[:, None, :]
    kff, Kfb, _, _ = IL.backward_pass(A, Bw, *IL.quadratic_model(obj, X, W), mu=1e-13)
    step = IL.linear_step(A, Bw, kff, Kfb, np.zeros(57))  # through the linearised dynamics
    np.testing.assert_allclose(step.ravel(), dense, rtol=1e-4, atol=1e-6 * np.abs(dense).max())


def test_refine_recovers_own_rollout(physics):
    """Perturbed torques (a random walk of 3 % of the limits per step) and initial state:
    refinement over 20 steps recovers the simulator's own markers to ≤ 0.5 mm, never raises the
    cost, keeps the torques and the initial state in their bounds, and returns the physics' own
    simulation of its initial state and torques."""
    truth = pd_motion(physics, 20)
    sk = physics.skeleton
    rng = np.random.default_rng(0)
    noise = 0.03 * sk.torque_limit * rng.standard_normal((20, 15))
    noise = np.cumsum(noise, axis=0) / np.sqrt(np.arange(1, 21))[:, None]
    u0 = np.clip(truth.u + noise, -0.9 * sk.torque_limit, 0.9 * sk.torque_limit)
    guess = perturbed_guess(truth, 0.002)[0]
    config = TR.TrackConfig(fit_scaling=False, w_torque=1e-6, w_smooth=1e-6, w_power=0.0,
                            w_s0=1e-6, ftol=1e-9)
    mask = np.ones(truth.markers.shape[:2], bool)
    X, U, hist, _ = IL.refine(physics, config, guess, u0, truth.markers, mask, IDX,
                              Scaler(False), iterations=40, x_guess=guess)

    def rmse(xs):
        p = physics.markers(np.asarray(xs)[:, :21]).numpy()
        return np.sqrt(((p - truth.markers) ** 2).sum(-1).mean())

    assert all(b <= a for a, b in zip(hist, hist[1:]))
    assert rmse(physics.simulate(guess[None], u0[None])[0].x) > 0.003  # genuinely off at first
    assert rmse(X) <= 5e-4
    again = physics.simulate(X[:1], U[None])[0]
    np.testing.assert_allclose(again.x, X, atol=1e-12)
    assert np.all(np.abs(U) <= sk.torque_limit)
    assert np.abs(X[0, :21] - guess[:21]).max() <= config.s0_q_bound + 1e-12


def test_track_markers_refines_after_the_windows(physics, truth):
    """With refinement on, track_markers reports its history and ends no worse than the windows
    alone on the same problem (the refinement starts from the windows' answer)."""
    guess = perturbed_guess(truth, 0.01)
    mask = np.ones(truth.markers.shape[:2], bool)
    base = TR.TrackConfig(fit_scaling=False, iterations=3, window=4, overlap=2, refine_iterations=0)
    windows = TR.track_markers(truth.markers, mask, MARKERS, physics=physics, config=base,
                               x_ik=guess)
    refined = TR.track_markers(truth.markers, mask, MARKERS, physics=physics,
                               config=dataclasses.replace(base, refine_iterations=5), x_ik=guess)
    assert windows.refine_history == []
    assert len(refined.refine_history) in range(1, 7)  # the start, then at most 5 iterations
    assert refined.marker_rmse_m <= windows.marker_rmse_m + 1e-9
    with pytest.raises(ConfigError, match="refine_iterations"):
        TR.TrackConfig(refine_iterations=-1)


def test_refine_starts_from_exactly_the_trajectory_handed_in(physics, truth):
    """Torques at or next to their limits and an initial state on its bound survive the
    tanh-space round trip: with no iteration, refine returns the very same trajectory (the
    walker is open-loop unstable, so a 0.1 % change of a saturated torque is not harmless)."""
    sk = physics.skeleton
    T = 8
    U = truth.u[:T].copy()
    U[2, 3] = sk.torque_limit[3] * (1 - 1e-9)
    U[4, 7] = -sk.torque_limit[7]
    config = TR.TrackConfig(fit_scaling=False)
    guess = truth.x[0].copy()
    x0 = guess.copy()
    x0[0] += config.s0_q_bound  # on the bound of the initial-state parameterisation
    mask = np.ones((T + 1, len(MARKERS)), bool)
    X, U_out, hist, converged = IL.refine(physics, config, x0, U, truth.markers[:T + 1], mask,
                                          IDX, Scaler(False), iterations=0, x_guess=guess)
    np.testing.assert_allclose(U_out, U, rtol=1e-14, atol=1e-12)
    np.testing.assert_allclose(X, physics.simulate(x0[None], U[None])[0].x, atol=1e-12)
    assert converged and len(hist) == 1

"""The differentiable scaling fit against scipy's lsq_linear, central differences and by hand."""

import numpy as np
import pytest
import torch
from scipy.optimize import lsq_linear

from gaitdrake.body import scaling as S
from gaitdrake.errors import ConfigError, DataError


def _problem(seed, B=4, T=30, M=5, p_valid=0.7):
    """Random walk-like batch: markers about a moving pelvis, data = scaled sim + noise, holes NaN."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, T)
    fb = np.stack([1.2 * t, 0.02 * np.sin(6 * t), 0.95 + 0.02 * np.cos(12 * t)], -1)
    fb = np.broadcast_to(fb, (B, T, 3)) + 0.01 * rng.normal(size=(B, T, 3))
    p = fb[:, :, None, :] + 0.3 * rng.normal(size=(B, T, M, 3))
    alpha = rng.uniform(0.3, 2.4, (B, 3))
    beta = rng.uniform(0.3, 2.4, (B, 3))
    gamma = rng.normal(size=(B, 3))
    x = (alpha[:, None, None] * (p - fb[:, :, None]) + beta[:, None, None] * fb[:, :, None]
         + gamma[:, None, None] + 0.05 * rng.normal(size=(B, T, M, 3)))
    mask = rng.uniform(size=(B, T, M)) < p_valid
    x[~mask] = np.nan
    return torch.tensor(p), torch.tensor(fb.copy()), torch.tensor(x), torch.tensor(mask)


def _design(p, fb, x, mask, bi, i):
    m = mask[bi].numpy()
    d = (p[bi, :, :, i] - fb[bi, :, None, i]).numpy()[m]
    f = np.broadcast_to(fb[bi, :, None, i].numpy(), m.shape)[m]
    return np.c_[d, f, np.ones_like(d)], x[bi, :, :, i].numpy()[m]


def _reference(p, fb, x, mask, bounds):
    lb, ub = bounds.arrays()
    B = p.shape[0]
    out = np.empty((B, 3, 3))
    for bi in range(B):
        for i in range(3):
            A, y = _design(p, fb, x, mask, bi, i)
            out[bi, i] = lsq_linear(A, y, bounds=(lb, ub), method="bvls", tol=1e-15).x
    return out


@pytest.mark.parametrize("solver", S.SOLVERS)
def test_matches_lsq_linear_interior_and_active(solver):
    bounds = S.ScalingBounds()
    lb, ub = bounds.arrays()
    n_active = n_free = 0
    for seed in range(3):
        p, fb, x, mask = _problem(seed)
        theta = torch.stack(S.fit(p, fb, x, mask, bounds, solver=solver), -1).numpy()
        ref = _reference(p, fb, x, mask, bounds)
        assert np.abs(theta - ref).max() <= 1e-6
        on_bound = np.isclose(ref, lb) | np.isclose(ref, ub)
        n_active += on_bound.sum()
        n_free += (~on_bound).sum()
    # both regimes were exercised
    assert n_active >= 10 and n_free >= 10


def test_masked_samples_affect_neither_values_nor_gradients():
    p, fb, x, mask = _problem(3)
    # a frame with no valid marker may carry a NaN pelvis too
    mask[0, 2] = False
    x[0, 2] = float("nan")
    fb[0, 2] = float("nan")
    x2 = torch.where(mask[..., None], x, torch.tensor(1e3, dtype=torch.float64))
    outs = []
    for xx in (x, x2):
        pp, ff, xx = (t.clone().requires_grad_() for t in (p, fb, xx))
        a, b, g = S.fit(pp, ff, xx, mask, solver="enumerate")
        (a.sum() + (b ** 2).sum() + g.sum()).backward()
        outs.append((torch.stack([a, b, g]).detach(), pp.grad, ff.grad, xx.grad))
    for k in range(4):
        assert torch.isfinite(outs[0][k]).all()
        assert torch.allclose(outs[0][k], outs[1][k], rtol=0, atol=1e-12)
    gp, gx = outs[0][1], outs[0][3]
    assert (gx[~mask] == 0).all() and (gp[~mask] == 0).all() and (outs[0][2][0, 2] == 0).all()
    assert (gx[mask].abs() > 0).any()
    # mask=None means "valid where x is finite": the same answer as the explicit mask
    implicit = torch.stack(S.fit(p, fb, x, solver="enumerate"))
    assert torch.allclose(implicit, outs[0][0], rtol=0, atol=1e-12)


def _gradcheck(bounds, solver, expect_fixed):
    p, fb, x, mask = _problem(7, B=1, T=5, M=3, p_valid=0.8)
    x = torch.where(mask[..., None], x, torch.zeros((), dtype=torch.float64))
    H, b = S.normal_equations(p, fb, x, mask)
    lb, ub = bounds.arrays()
    _, fixed, pinned = S.solve_box_qp(H.reshape(3, 3, 3).numpy(), b.reshape(3, 3).numpy(), lb, ub, "enumerate")
    assert not pinned.any()
    assert fixed.any() == expect_fixed and (~fixed).any()
    inputs = tuple(t.clone().requires_grad_() for t in (p, fb, x))

    def f(pp, ff, xx):
        return torch.stack(S.fit(pp, ff, xx, mask, bounds, solver=solver), -1)

    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)
    return torch.from_numpy(fixed.reshape(1, 3, 3)), inputs, f


@pytest.mark.parametrize("solver", ["enumerate", "drake-osqp"])
def test_gradcheck_interior(solver):
    wide = S.ScalingBounds(alpha=(-10.0, 10.0), beta=(-10.0, 10.0), gamma=(-10.0, 10.0))
    _gradcheck(wide, solver, expect_fixed=False)


@pytest.mark.parametrize("solver", ["enumerate", "drake-osqp"])
def test_gradcheck_active(solver):
    tight = S.ScalingBounds(alpha=(0.5, 1.5), beta=(0.5, 1.5), gamma=(-1.0, 1.0))
    fixed, inputs, f = _gradcheck(tight, solver, expect_fixed=True)
    # an active bound fixes its variable: no gradient flows through it
    theta = f(*inputs)
    (theta * fixed).sum().backward()
    assert all((t.grad == 0).all() for t in inputs)


def test_all_masked_gives_defaults_with_zero_gradients():
    p, fb, x, mask = _problem(4, B=2)
    mask[0] = False
    x = torch.where(mask[..., None], x, torch.nan)
    pp, ff, xx = (t.clone().requires_grad_() for t in (p, fb, x))
    a, b, g = S.fit(pp, ff, xx, mask)
    assert torch.equal(a[0], torch.ones(3, dtype=torch.float64))
    assert torch.equal(b[0], torch.ones(3, dtype=torch.float64))
    assert torch.equal(g[0], torch.zeros(3, dtype=torch.float64))
    (a.sum() + b.sum() + g.sum()).backward()
    for t in (pp, ff, xx):
        assert torch.isfinite(t.grad).all() and (t.grad[0] == 0).all()
    assert (xx.grad[1] != 0).any()
    # the default is clipped into a box that excludes it
    box = S.ScalingBounds(alpha=(1.5, 2.0), beta=(0.2, 0.5), gamma=(0.1, 0.3))
    a, b, g = S.fit(p, fb, x, mask, box)
    assert torch.equal(torch.stack([a[0], b[0], g[0]]), torch.tensor([[1.5] * 3, [0.5] * 3, [0.1] * 3],
                                                                        dtype=torch.float64))


@pytest.mark.parametrize("solver", S.SOLVERS)
def test_degenerate_axes_pin_and_fit_the_rest(solver):
    p, fb, x, mask = _problem(5, B=2)
    # batch 0: no marker spread about the pelvis on z -> alpha_z undetermined
    p[0, :, :, 2] = fb[0, :, None, 2]
    # batch 1: the pelvis does not move on y -> beta_y undetermined, gamma_y the mean residual
    fb[1, :, 1] = 0.3
    p[1, :, :, 1] = 0.3 + 0.3 * torch.randn(p.shape[1], p.shape[2], generator=torch.Generator().manual_seed(0),
                                            dtype=torch.float64)
    pp, ff, xx = (t.clone().requires_grad_() for t in (p, fb, x))
    bounds = S.ScalingBounds()
    a, b, g = S.fit(pp, ff, xx, mask, bounds, solver=solver)
    assert a[0, 2] == 1.0 and b[1, 1] == 1.0
    lb, ub = bounds.arrays()
    # the pinned problems still reach the least-squares optimum, with the others fitted
    A, y = _design(p, fb, x, mask, 0, 2)
    r = lsq_linear(A[:, 1:], y - A[:, 0], bounds=(lb[1:], ub[1:]), method="bvls", tol=1e-15)
    assert np.allclose([b[0, 2].item(), g[0, 2].item()], r.x, atol=1e-8)
    full = lsq_linear(A, y, bounds=(lb, ub), method="bvls", tol=1e-15)
    assert abs(r.cost - full.cost) <= 1e-9 * (1 + full.cost)
    A, y = _design(p, fb, x, mask, 1, 1)
    mean_residual = np.mean(y - a[1, 1].item() * A[:, 0] - 0.3)
    assert abs(g[1, 1].item() - mean_residual) <= 1e-10
    full = lsq_linear(A, y, bounds=(lb, ub), method="bvls", tol=1e-15)
    mine = 0.5 * np.sum((A @ np.array([a[1, 1].item(), 1.0, g[1, 1].item()]) - y) ** 2)
    assert abs(mine - full.cost) <= 1e-9 * (1 + full.cost)
    (a.sum() + b.sum() + g.sum()).backward()
    assert all(torch.isfinite(t.grad).all() for t in (pp, ff, xx))


def test_undetermined_order_and_threshold():
    # regressors (d, f, 1): f = 2 * 1 -> beta undetermined; d independent -> alpha kept
    rng = np.random.default_rng(0)
    d = rng.normal(size=50)
    A = np.c_[d, 2 * np.ones(50), np.ones(50)]
    H = (A.T @ A)[None]
    assert S.undetermined(H).tolist() == [[False, True, False]]
    A[:, 1] += 1e-2 * rng.normal(size=50)  # a real, if small, pelvis motion is kept
    assert S.undetermined((A.T @ A)[None]).tolist() == [[False, False, False]]
    assert S.undetermined(np.zeros((1, 3, 3))).tolist() == [[True, True, True]]


def test_drake_program_built_once_and_reused():
    qp = S.drake_qp()
    assert S.drake_qp() is qp
    prog, builds, solves, fallbacks = qp.prog, qp.builds, qp.solves, qp.fallbacks
    for seed in range(3):
        p, fb, x, mask = _problem(seed, B=2)
        S.fit(p, fb, x, mask, solver="drake-osqp")
        S.fit(p, fb, x, mask, solver="drake-clarabel")
    assert S.drake_qp() is qp and qp.prog is prog and qp.builds == builds == 1
    assert qp.solves == solves + 3 * 2 * 2 * 3
    assert qp.fallbacks == fallbacks
    assert len(qp.prog.GetAllCosts()) == 1 and len(qp.prog.bounding_box_constraints()) == 1


def test_apply_reproduces_noise_free_data_and_float32():
    p, fb, x, mask = _problem(6, B=3, p_valid=1.0)
    alpha = torch.tensor([[1.1, 0.9, 1.3], [0.7, 1.6, 1.0], [1.0, 1.0, 1.9]], dtype=torch.float64)
    beta = torch.tensor([[1.2, 0.8, 1.0], [1.5, 1.0, 0.6], [0.9, 1.7, 1.1]], dtype=torch.float64)
    gamma = torch.tensor([[0.1, -0.2, 0.0], [2.0, 0.3, -1.0], [0.0, 0.0, 0.05]], dtype=torch.float64)
    x = S.apply(p, fb, alpha, beta, gamma)
    a, b, g = S.fit(p, fb, x)
    for est, true in ((a, alpha), (b, beta), (g, gamma)):
        assert torch.allclose(est, true, rtol=0, atol=1e-9)
    assert torch.allclose(S.apply(p, fb, a, b, g), x, rtol=0, atol=1e-9)
    # float32 inputs are fitted in float64: the only error is the inputs' rounding, at most
    # eps32 / 2 of the largest coordinate, which this well-conditioned design amplifies little
    fit32 = S.fit(p.float(), fb.float(), x.float())
    tol = 100 * torch.finfo(torch.float32).eps * x.abs().max().item()
    for est, true in zip(fit32, (alpha, beta, gamma)):
        assert est.dtype == torch.float64 and (est - true).abs().max().item() <= tol


def test_bounds_and_inputs_are_validated():
    with pytest.raises(ConfigError):
        S.ScalingBounds(alpha=(2.0, 1.0))
    with pytest.raises(ConfigError):
        S.ScalingBounds(gamma=(-float("inf"), 1.0))
    p, fb, x, mask = _problem(0, B=1)
    with pytest.raises(ConfigError):
        S.fit(p, fb, x, mask, solver="gurobi")
    with pytest.raises(ValueError):
        S.fit(p, fb[:, :-1], x, mask)
    with pytest.raises(DataError, match=r"\[1\]"):
        p2 = p.repeat(2, 1, 1, 1)
        p2[1, 0, mask[0, 0].nonzero()[0, 0], 0] = float("nan")
        S.fit(p2, fb.repeat(2, 1, 1), x.repeat(2, 1, 1, 1), mask.repeat(2, 1, 1))
    # NaN in simulated markers where the data are masked is fine
    p3 = p.clone()
    p3[~mask] = float("nan")
    assert torch.isfinite(torch.stack(S.fit(p3, fb, x, mask))).all()


def test_drake_polish_falls_back_when_the_active_set_is_wrong(monkeypatch):
    # read every variable within half the box of a bound as active: the KKT check must reject
    # those guesses and the enumeration must still return the optimum
    monkeypatch.setattr(S, "ACTIVE_RTOL", 0.5)
    p, fb, x, mask = _problem(1)
    bounds = S.ScalingBounds()
    qp = S.drake_qp()
    before = qp.fallbacks
    theta = torch.stack(S.fit(p, fb, x, mask, bounds, solver="drake-osqp"), -1).numpy()
    assert qp.fallbacks > before
    assert np.abs(theta - _reference(p, fb, x, mask, bounds)).max() <= 1e-6

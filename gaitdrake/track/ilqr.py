"""Whole-trial refinement of a tracked trajectory by iterative LQR (Gauss-Newton DDP).

Windowed shooting (gaitdrake.track.shooting) is greedy: a window commits its torques seeing at most
`overlap` steps ahead, so a slow drift (a trunk leaning off, a pelvis sliding sideways) builds up
across windows and is fitted late and badly. Plain shooting over the whole trial cannot fix that:
the skeleton is an unstable system, and one torque early on moves every later frame, so the
single-shooting Jacobian is badly conditioned and long trial steps fall over. iLQR optimises the
same torques over the whole trial but steps through them with the time-varying feedback of the
local LQR solution (Li & Todorov 2004; Tassa et al. 2012), w_k = w̄_k + α k_k + K_k (z_k − z̄_k),
which keeps each trial rollout near the nominal one however long the horizon.

Decision variables are tanh-space torques w_k (u_k = τ_max ⊙ tanh(w_k)) and, optionally, the
initial state (bounded around its guess with the windows' prior, minimised through the value
function at k = 0). The objective is gaitdrake.track.objective's over the whole trial, with the
saturation term. The smoothness and power terms couple a torque to its predecessor, so the LQR
state is augmented, z_k = [x_k (42), w_{k−1} (15)]. Each iteration costs one batched exact
Jacobian evaluation of all T steps (Physics.step_jacobians, split over the workers), the
analytic marker Jacobians, a backward Riccati pass (57 × 57) and one or a few double rollouts
for the line search.
"""
from __future__ import annotations

import numpy as np

from gaitdrake.errors import DivergenceError
from gaitdrake.track.objective import Objective, s0_bound

ALPHAS = (1.0, 0.5, 0.25, 0.1)  # line-search step fractions, tried in order
MU_START, MU_MIN, MU_MAX = 1e-4, 1e-9, 1e6  # Levenberg damping of Q_ww, relative to its diagonal
# Largest change per iteration of a tanh-space torque w (element-wise) and of the initial state's
# tanh-space parameter: beyond |w| ~ 2 tanh saturates, and a long step would strand a torque on
# its limit with a vanishing gradient.
MAX_DW, MAX_DA = 0.9, 0.3


def rollout(physics, x0, W: np.ndarray, K=None, Xbar=None, Wbar=None):
    """Double rollout from x0 [42] of tanh-space torques W [T, 15] (the feed-forward when K is
    given: then w_k = W_k + K_k (z_k − z̄_k), the change from the nominal boxed by MAX_DW, with
    K [T, 15, 57] and the nominal Xbar [T+1, 42], Wbar [T, 15]). Returns (X [T+1, 42],
    W_used [T, 15]) or None if the simulation diverges."""
    lim = physics.skeleton.torque_limit
    L = physics.skeleton.layout
    T = W.shape[0]
    X = np.empty((T + 1, L.nx))
    X[0] = x0
    W_used = np.empty_like(W)
    w_prev_dev = np.zeros(L.nu)  # w_{k−1} − w̄_{k−1} (w_{−1} is not a variable)
    try:
        for k in range(T):
            w = W[k]
            if K is not None:
                dev = w - Wbar[k] + K[k] @ np.concatenate([X[k] - Xbar[k], w_prev_dev])
                w_prev_dev = np.clip(dev, -MAX_DW, MAX_DW)
                w = Wbar[k] + w_prev_dev
            W_used[k] = w
            X[k + 1] = physics.step_array(X[k][None], (lim * np.tanh(w))[None], t=k)[0]
    except DivergenceError:
        return None
    return (X, W_used) if np.isfinite(X).all() else None


def quadratic_model(objective: Objective, X, W):
    """Gauss-Newton model of the objective around (X [T+1, 42], W [T, 15]), per time step, in
    the augmented state z_k = [x_k, w_{k−1}] (57) and control w_k (15): gradients Rᵀr and
    Hessians RᵀR of the residual blocks (objective.residuals with jacobian).

    Returns lz [T+1, 57], lzz [T+1, 57, 57], lw [T, 15], lww [T, 15, 15], lwz [T, 15, 57].
    """
    L, T = objective.L, objective.T
    nq, nu, nx, nz = L.nq, L.nu, L.nx, L.nx + L.nu
    parts, B = objective.residuals(X, W, jacobian=True)
    lz = np.zeros((T + 1, nz))
    lzz = np.zeros((T + 1, nz, nz))
    lw = np.zeros((T, nu))
    lww = np.zeros((T, nu, nu))
    lwz = np.zeros((T, nu, nz))
    diag = np.arange(nu)
    # markers: ∂r_k/∂q_k; the scored frames are all T+1
    Jr = B["marker_q"].reshape(T + 1, -1, nq)
    r = parts["marker"].reshape(T + 1, -1)
    lz[:, :nq] += np.einsum("kr,krq->kq", r, Jr)
    lzz[:, :nq, :nq] += np.einsum("krq,krp->kqp", Jr, Jr)
    jq = L.joint_q
    act = B["limits_q"]
    lz[:, jq] += act * parts["limits"]
    lzz[:, jq, jq] += act ** 2
    # power at k = 1..T: r = c tanh(w_{k−1}) ⊙ v_k, both inside z_k
    jv = nq + L.joint_v
    for k in range(1, T + 1):
        g = np.zeros((nu, nz))
        g[diag, jv] = B["power_v"][k - 1]
        g[diag, nx + diag] = B["power_w"][k - 1]
        lz[k] += g.T @ parts["power"][k - 1]
        lzz[k] += g.T @ g
    for name in ("torque", "saturation"):  # r = c f(w_k): diagonal in w_k
        if name not in parts:
            continue
        dw = B[f"{name}_w"]
        lw += dw * parts[name]
        lww[:, diag, diag] += dw ** 2
    _smoothness(objective, parts["smooth"], B["smooth_w"], lz, lzz, lw, lww, lwz)
    return lz, lzz, lw, lww, lwz


def _smoothness(objective, rs, ds, lz, lzz, lw, lww, lwz) -> None:
    """Add the smoothness residuals r = c (tanh(w_k) − tanh(w_{k−1})) to the model in place; row
    i of rs belongs to stage k = i + objective.smooth_first."""
    nx, nu = objective.L.nx, objective.L.nu
    diag = np.arange(nu)
    for i, k in enumerate(range(objective.smooth_first, objective.T)):
        a = ds[k]  # ∂/∂w_k
        lw[k] += a * rs[i]
        lww[k, diag, diag] += a ** 2
        if k >= 1:  # w_{k−1} is part of z_k (for k = 0 it is a constant)
            b = -ds[k - 1]
            lz[k, nx:] += b * rs[i]
            lzz[k, nx + diag, nx + diag] += b ** 2
            lwz[k, diag, nx + diag] += a * b


def backward_pass(A, Bw, lz, lzz, lw, lww, lwz, mu: float):
    """Riccati recursion of the Gauss-Newton model. A [T, 42, 42], Bw = ∂x_{k+1}/∂w_k [T, 42, 15].

    Returns (k [T, 15], K [T, 15, 57], expected reduction terms (Σ kᵀQ_w, Σ ½ kᵀQ_ww k), and the
    value function's gradient and Hessian at z_0 ([57], [57, 57]), for the initial state), or
    None when a regularised Q_ww is not positive definite.
    """
    T, nx, nu = Bw.shape
    nz = nx + nu
    Vz, Vzz = lz[T].copy(), lzz[T].copy()
    kff = np.zeros((T, nu))
    Kfb = np.zeros((T, nu, nz))
    d1 = d2 = 0.0
    for k in range(T - 1, -1, -1):
        # z_{k+1} = [A x_k + Bw δw, w_k]: F_z = [[A, 0], [0, 0]], F_w = [[Bw], [I]]
        Vxx, Vxw, Vww = Vzz[:nx, :nx], Vzz[:nx, nx:], Vzz[nx:, nx:]
        Vx, Vw = Vz[:nx], Vz[nx:]
        Ak, Bk = A[k], Bw[k]
        Qz = lz[k].copy()
        Qz[:nx] += Ak.T @ Vx
        Qw = lw[k] + Bk.T @ Vx + Vw
        Qzz = lzz[k].copy()
        Qzz[:nx, :nx] += Ak.T @ Vxx @ Ak
        BtVxx = Bk.T @ Vxx
        cross = Bk.T @ Vxw
        Qww = lww[k] + BtVxx @ Bk + cross + cross.T + Vww
        Qwz = lwz[k].copy()
        Qwz[:, :nx] += BtVxx @ Ak + Vxw.T @ Ak
        # Levenberg damping of the torque step
        reg = Qww + mu * np.diag(np.diag(Qww) + 1e-12)
        try:
            C = np.linalg.cholesky(reg)
        except np.linalg.LinAlgError:
            return None
        sol = np.linalg.solve(C.T, np.linalg.solve(C, np.column_stack([Qw, Qwz])))
        kk, KK = -sol[:, 0], -sol[:, 1:]
        kff[k], Kfb[k] = kk, KK
        d1 += kk @ Qw
        d2 += 0.5 * kk @ Qww @ kk
        Vz = Qz + KK.T @ (Qww @ kk) + KK.T @ Qw + Qwz.T @ kk
        Vzz = Qzz + KK.T @ Qww @ KK + KK.T @ Qwz + Qwz.T @ KK
        Vzz = 0.5 * (Vzz + Vzz.T)
    return kff, Kfb, (d1, d2), (Vz, Vzz)


def _atanh(y):
    """arctanh that reproduces its argument through tanh to ~1e-16 even next to ±1.

    The start must be exactly the trajectory handed in: the walker is open-loop unstable, so
    clipping a saturated torque by even 0.1 % of its limit can move the whole rollout by
    centimetres. Torques at their limits keep a vanishing gradient and stay there."""
    return np.arctanh(np.clip(y, -1.0 + 1e-15, 1.0 - 1e-15))


def linear_step(A, Bw, kff, Kfb, dz0):
    """The step of the torques through the linearised dynamics: δw_k = k_k + K_k δz_k,
    δz_{k+1} = [A_k δx_k + Bw_k δw_k, δw_k] from δz_0 [57]. Returns δW [T, 15]; for the
    Gauss-Newton model (μ → 0) it is the dense Gauss-Newton step over all torques."""
    nx = A.shape[1]
    dz = dz0.copy()
    dW = np.empty_like(kff)
    for k in range(kff.shape[0]):
        dW[k] = kff[k] + Kfb[k] @ dz
        dz = np.concatenate([A[k] @ dz[:nx] + Bw[k] @ dW[k], dW[k]])
    return dW



class _Start:
    """The initial state: fixed at x0, or free (x_guess given), x0 = x_guess + b ⊙ tanh(a) with
    b = s0_bound and the objective's prior on a, starting from the a that gives the x0 passed."""

    def __init__(self, objective: Objective, config, x0, x_guess):
        self.objective = objective
        self.free = x_guess is not None
        if self.free:
            self.x_guess, self.bound = x_guess, s0_bound(objective.L, config)
            self.a = _atanh((np.asarray(x0) - x_guess) / self.bound)
            self.x0 = self.x_of(self.a)
        else:
            self.a, self.x0 = None, np.asarray(x0, float)

    def x_of(self, a: np.ndarray) -> np.ndarray:
        return self.x_guess + self.bound * np.tanh(a)

    def prior(self, a) -> float:
        """The prior's cost at a (0 for a fixed initial state, a = None)."""
        return 0.0 if a is None else float(np.sum(self.objective.prior(a) ** 2))

    def step(self, Vz: np.ndarray, Vzz: np.ndarray, mu: float):
        """The damped Newton step δa of V_0(D δa) + prior (D = ∂x0/∂a, diagonal), from the value
        function at z_0 (Vz [57], Vzz [57, 57]). Returns (δa or None, δz_0 [57], and the step's
        expected-reduction terms (gᵀδa, ½ δaᵀH δa))."""
        dz0 = np.zeros(Vz.shape[0])
        if not self.free:
            return None, dz0, 0.0, 0.0
        nx = self.bound.shape[0]
        D = self.bound * (1.0 - np.tanh(self.a) ** 2)
        Jp = self.objective.prior_jacobian(self.a)
        g = D * Vz[:nx] + Jp * self.objective.prior(self.a)
        H = D[:, None] * Vzz[:nx, :nx] * D[None, :] + np.diag(Jp ** 2)
        da = -np.linalg.solve(H + mu * np.diag(np.diag(H) + 1e-12), g)
        dz0[:nx] = D * da
        return da, dz0, da @ g, 0.5 * da @ H @ da


def _line_search(physics, objective, start: _Start, X, W, cost: float, step):
    """Try the step (kff, Kfb, dW, da, d1, d2) at the fractions ALPHAS of its box. At each, two
    trial rollouts: through the feedback (robust over long unstable horizons) and open loop (the
    dense Gauss-Newton step dW, which the feedback's nonlinear corrections can spoil on short
    ones); the better is kept. Returns (cost, (X, W), a) of the first fraction that lowers the
    cost by a fair share of the model's prediction, or None."""
    kff, Kfb, dW, da, d1, d2 = step
    box = min(1.0, MAX_DA / max(np.abs(da).max(), 1e-300)) if da is not None else 1.0
    for alpha in (box * f for f in ALPHAS):
        a_new = None if da is None else start.a + alpha * da
        x0_new = start.x0 if da is None else start.x_of(a_new)
        expected = -2.0 * (alpha * d1 + alpha ** 2 * d2)  # cost = r·r: twice the model's
        best = None
        for cand in (rollout(physics, x0_new, W + alpha * kff, Kfb, X, W),
                     rollout(physics, x0_new, W + np.clip(alpha * dW, -MAX_DW, MAX_DW))):
            if cand is None:
                continue
            c = objective.cost(*cand) + start.prior(a_new)
            if best is None or c < best[0]:
                best = (c, cand)
        if best is not None:
            new, trial = best
            if new < cost and (expected <= 0 or (cost - new) >= 1e-4 * expected):
                return new, trial, a_new
    return None


def _iterate(physics, objective, start: _Start, X, W, cost: float, mu: float):
    """One iLQR iteration from (X, W): linearise once, then raise the damping mu until a step
    is accepted. Returns ((cost, (X, W), a) or None when no damping up to MU_MAX finds a
    descent, mu)."""
    lim = objective.lim
    _, A, Bu = physics.step_jacobians(X[:-1], lim * np.tanh(W))
    Bw = Bu * (lim * (1.0 - np.tanh(W) ** 2))[:, None, :]
    model = quadratic_model(objective, X, W)
    while mu <= MU_MAX:
        back = backward_pass(A, Bw, *model, mu)
        if back is not None:
            kff, Kfb, (d1, d2), (Vz, Vzz) = back
            da, dz0, e1, e2 = start.step(Vz, Vzz, mu)
            dW = linear_step(A, Bw, kff, Kfb, dz0)
            found = _line_search(physics, objective, start, X, W, cost,
                                 (kff, Kfb, dW, da, d1 + e1, d2 + e2))
            if found is not None:
                return found, mu
        mu *= 10.0
    return None, mu


def refine(physics, config, x0, U, meas, mask, idx, scaler, *, iterations: int,
           x_guess=None, u_before=None, progress=None):
    """iLQR refinement of a whole tracked trajectory.

    x0 [42] initial state; U [T, 15] (N m) the torques to start from (e.g. the windows');
    meas [T+1, M, 3] (m, 0 where masked), mask [T+1, M]; idx [M] model marker indices; scaler:
    gaitdrake.track.objective.Scaler over the whole trajectory; iterations: Jacobian evaluations
    at most; x_guess [42] or None: when given, the initial state is optimised too, as in the
    first shooting window: x0 = x_guess + b ⊙ tanh(a) (b = config.s0_q_bound / s0_v_bound) with
    the prior w_s0 · mean tanh(a)², starting from the a that gives the x0 passed; when None, x0
    is fixed. u_before [15] (N m) or None: the torque before step 0 (smoothness across a seam);
    progress: optional callable(iteration, cost) for a progress display.
    Returns (X [T+1, 42], U [T, 15] (N m), cost history, converged): converged = an iteration
    lowered the cost by less than config.ftol (relative), or no damping found a descent step.
    """
    obj = Objective(physics.skeleton, config, meas, mask, idx, scaler, u_before=u_before,
                    saturation=True)
    start = _Start(obj, config, x0, x_guess)
    W = _atanh(np.asarray(U) / obj.lim)
    first = rollout(physics, start.x0, W)
    if first is None:
        raise DivergenceError("track refine: the starting torques make the simulation diverge")
    X = first[0]
    cost = obj.cost(X, W) + start.prior(start.a)
    history, converged, mu = [cost], iterations == 0, MU_START
    for it in range(iterations):
        found, mu = _iterate(physics, obj, start, X, W, cost, mu)
        if found is None:
            converged = True  # no descent at any damping: a (local) minimum
            break
        mu = max(mu / 3.0, MU_MIN)
        new, (X, W), a = found
        if start.free:
            start.a, start.x0 = a, X[0].copy()
        drop, cost = cost - new, new
        history.append(cost)
        if progress is not None:
            progress(it, cost)
        if drop <= config.ftol * (cost + drop):
            converged = True
            break
    return X, obj.lim * np.tanh(W), history, converged

"""Whole-trial refinement of a tracked trajectory by iterative LQR (Gauss-Newton DDP).

Windowed shooting (gaitdrake.track.shooting) is greedy: a window commits its torques seeing at most
`overlap` steps ahead, so a slow drift (a trunk leaning off, a pelvis sliding sideways) builds up
across windows and is fitted late and badly. Plain shooting over the whole trial cannot fix that:
the skeleton is an unstable system, and one torque early on moves every later frame, so the
single-shooting Jacobian is badly conditioned and long trial steps fall over. iLQR optimises the
same torques over the whole trial but steps through them with the time-varying feedback of the
local LQR solution (Li & Todorov 2004; Tassa et al. 2012), w_k = w̄_k + α k_k + K_k (z_k − z̄_k),
which keeps each trial rollout near the nominal one however long the horizon.

Decision variables are tanh-space torques w_k (u_k = τ_max ⊙ tanh(w_k), always within limits, as
in the windows) and, optionally, the initial state (bounded around its guess with the windows'
prior, minimised through the value function at k = 0). The objective is the windowed Gauss-Newton objective over the whole trial, cost = r·r with

    marker:  √(w_marker / (N · 1 cm²)) (x̂_k − x_k)         over the N measured (frame, marker)
    torque:  √(w_torque / (T·15)) u_k/τ_max
    smooth:  √(w_smooth / ((T−1)·15)) (u_k − u_{k−1})/τ_max
    power:   √(w_power / (T·15)) (u_{k−1}/τ_max) ⊙ q̇_joint,k
    limits:  √(w_limits / ((T+1)·15)) (joint-limit violation of q_k, rad)
    saturation: √(w_saturation / (T·15)) sign(w_k) (|w_k| − 3)₊   (refinement only)

(the last keeps torques out of the deep tanh saturation, where their gradient vanishes and
they stay frozen at a limit; 0 by default)

where x̂ is the scaled simulated marker (gaitdrake.body.scaling, refitted at every evaluation and held
fixed inside each linearisation: variable projection, as in gaitdrake.track.multiple_shooting). The smoothness
and power terms couple a torque to its predecessor, so the LQR state is augmented,
z_k = [x_k (42), w_{k−1} (15)]. Each iteration costs one batched exact Jacobian evaluation of all
T steps (Physics.step_jacobians, split over the workers), the analytic marker Jacobians, a
backward Riccati pass (57 × 57, negligible) and one or a few double rollouts for the line search.
"""
from __future__ import annotations

import math

import numpy as np

from gaitdrake.errors import DivergenceError
from gaitdrake.body.skeleton import MarkerKinematics
from gaitdrake.track.multiple_shooting import limit_violation, scaled_markers

CM2 = 1e-4  # (1 cm)² in m², as in gaitdrake.track.shooting
ALPHAS = (1.0, 0.5, 0.25, 0.1)  # line-search step fractions, tried in order
MU_START, MU_MIN, MU_MAX = 1e-4, 1e-9, 1e6  # Levenberg damping of Q_ww, relative to its diagonal
# Largest change per iteration of a tanh-space torque w (element-wise) and of the initial state's
# tanh-space parameter, as the trust box of gaitdrake.track.multiple_shooting: beyond |w| ~ 2 tanh saturates,
# and a long step would strand a torque on its limit with a vanishing gradient.
MAX_DW, MAX_DA = 0.9, 0.3
# |w| beyond which the saturation term (config.w_saturation) acts: tanh(3) = 0.995, so deeper
# torques are at their limit in effect but have lost their gradient (tanh'(5) = 2e-4).
W_SAT = 3.0


class _Objective:
    """The refinement objective of one trajectory: costs, residual Jacobians, scaling.

    x0 [42] fixed initial state; meas [T+1, M, 3] (m, 0 where masked), mask [T+1, M]; idx [M]
    model marker indices; scaler: gaitdrake.track.shooting._Scaler; u_before [15] (N m) or None: the torque
    before step 0 (smoothness across a seam).
    """

    def __init__(self, physics, config, x0, meas, mask, idx, scaler, u_before=None):
        sk = physics.skeleton
        self.physics, self.sk, self.L = physics, sk, sk.layout
        self.fk = MarkerKinematics(sk)
        self.x0, self.meas, self.mask = np.asarray(x0, float), meas, mask
        self.idx, self.scaler = np.asarray(idx), scaler
        self.lim = sk.torque_limit
        self.T = meas.shape[0] - 1
        T, nu = self.T, self.L.nu
        self.u_prev = None if u_before is None else np.asarray(u_before) / self.lim
        n_smooth = (T - 1 + (u_before is not None)) * nu
        self.c_marker = math.sqrt(config.w_marker / CM2 / max(1, int(mask.sum())))
        self.c_torque = math.sqrt(config.w_torque / (T * nu))
        self.c_smooth = math.sqrt(config.w_smooth / max(1, n_smooth))
        self.c_power = math.sqrt(config.w_power / (T * nu))
        self.c_limits = math.sqrt(config.w_limits / ((T + 1) * nu))
        self.c_sat = math.sqrt(config.w_saturation / (T * nu))

    # --------------------------------------------------------------------------- rollouts
    def simulate(self, W: np.ndarray, K=None, Xbar=None, Wbar=None, x0=None):
        """Double rollout from x0 (default self.x0). W [T, 15] tanh-space torques (the
        feed-forward when K is given: then w_k = W_k + K_k (z_k − z̄_k) with K [T, 15, 57] and the
        nominal Xbar [T+1, 42], Wbar [T, 15]). Returns (X [T+1, 42], W_used [T, 15]) or None if
        the simulation diverges."""
        T = self.T
        X = np.empty((T + 1, self.L.nx))
        X[0] = self.x0 if x0 is None else x0
        W_used = np.empty_like(W)
        w_prev_dev = np.zeros(self.L.nu)  # w_{k−1} − w̄_{k−1} (w_{−1} is not a variable)
        try:
            for k in range(T):
                w = W[k]
                if K is not None:  # the change from the nominal, feedback included, is boxed
                    dev = w - Wbar[k] + K[k] @ np.concatenate([X[k] - Xbar[k], w_prev_dev])
                    w_prev_dev = np.clip(dev, -MAX_DW, MAX_DW)
                    w = Wbar[k] + w_prev_dev
                W_used[k] = w
                X[k + 1] = self.physics.step_array(X[k][None], (self.lim * np.tanh(w))[None], t=k)[0]
        except DivergenceError:
            return None
        return (X, W_used) if np.isfinite(X).all() else None

    # ------------------------------------------------------------------------------ cost
    def residual_parts(self, X, W, jacobian: bool = False):
        """Residual blocks of (X [T+1, 42], W [T, 15]); cost = Σ of their squares.

        Returns a dict of arrays; with jacobian=True also the marker Jacobians dx̂/dq
        [T+1, M, 3, 21] of the scaled markers (gaitdrake.track.multiple_shooting.scaled_markers).
        """
        L = self.L
        x_hat, _, Jx = scaled_markers(self.fk, L, X, self.idx, self.scaler, self.meas, self.mask,
                                      jacobian=jacobian)
        un = np.tanh(W)
        du = np.diff(un, axis=0)
        if self.u_prev is not None:
            du = np.concatenate([un[:1] - self.u_prev, du])
        parts = {
            "marker": self.c_marker * (x_hat - self.meas) * self.mask[..., None],
            "torque": self.c_torque * un,
            "smooth": self.c_smooth * du,
            "power": self.c_power * un * X[1:, L.nq + L.joint_v],
            "limits": self.c_limits * limit_violation(self.sk, X[:, L.joint_q]),
            "saturation": self.c_sat * np.sign(W) * np.maximum(np.abs(W) - W_SAT, 0.0),
        }
        return (parts, Jx) if jacobian else parts

    def cost(self, X, W) -> float:
        return float(sum(np.sum(v ** 2) for v in self.residual_parts(X, W).values()))

    # ----------------------------------------------------------------- quadratic model
    def quadratic_model(self, X, W):
        """Gauss-Newton model of the cost around (X, W), per time step, in the augmented state
        z_k = [x_k, w_{k−1}] (57) and control w_k (15): gradients Rᵀr and Hessians RᵀR.

        Returns lz [T+1, 57], lzz [T+1, 57, 57], lw [T, 15], lww [T, 15, 15], lwz [T, 15, 57].
        """
        L, nq, nu, T = self.L, self.L.nq, self.L.nu, self.T
        nx, nz = L.nx, L.nx + L.nu
        parts, Jx = self.residual_parts(X, W, jacobian=True)
        lz = np.zeros((T + 1, nz))
        lzz = np.zeros((T + 1, nz, nz))
        lw = np.zeros((T, nu))
        lww = np.zeros((T, nu, nu))
        lwz = np.zeros((T, nu, nz))
        # markers: r_k = c m_k ⊙ (x̂_k − x_k), ∂r_k/∂q_k = c m_k Jx_k
        Jr = (self.c_marker * self.mask[..., None, None] * Jx).reshape(T + 1, -1, nq)
        r = parts["marker"].reshape(T + 1, -1)
        lz[:, :nq] += np.einsum("kr,krq->kq", r, Jr)
        lzz[:, :nq, :nq] += np.einsum("krq,krp->kqp", Jr, Jr)
        # joint limits: ∂r/∂q_joint = c (1 where violated)
        jq = L.joint_q
        act = (parts["limits"] != 0) * self.c_limits
        lz[:, jq] += act * parts["limits"]
        lzz[:, jq, jq] += act ** 2
        sech2 = 1.0 - np.tanh(W) ** 2  # ∂tanh(w)/∂w [T, 15]
        wz = slice(nx, nz)  # w_{k−1} inside z_k
        # power at k = 1..T: r = c tanh(w_{k−1}) ⊙ v_k, both inside z_k
        jv = nq + L.joint_v
        rp = parts["power"]
        dv = self.c_power * np.tanh(W)  # ∂r/∂v_k
        dwp = self.c_power * X[1:, jv] * sech2  # ∂r/∂w_{k−1}
        for k in range(1, T + 1):
            g = np.zeros((nu, nz))
            g[np.arange(nu), jv] = dv[k - 1]
            g[np.arange(nu), nx + np.arange(nu)] = dwp[k - 1]
            lz[k] += g.T @ rp[k - 1]
            lzz[k] += g.T @ g
        # torque at k = 0..T−1: r = c tanh(w_k)
        dt_ = self.c_torque * sech2
        lw += dt_ * parts["torque"]
        lww[:, np.arange(nu), np.arange(nu)] += dt_ ** 2
        # saturation: r = c sign(w) (|w| − W_SAT)₊, ∂r/∂w = c where |w| > W_SAT
        ds = self.c_sat * (np.abs(W) > W_SAT)
        lw += ds * parts["saturation"]
        lww[:, np.arange(nu), np.arange(nu)] += ds ** 2
        # smoothness: r = c (tanh(w_k) − tanh(w_{k−1})); row k−k0 of "smooth" belongs to stage k
        rs = parts["smooth"]
        k0 = 0 if self.u_prev is not None else 1
        for i, k in enumerate(range(k0, T)):
            a = self.c_smooth * sech2[k]  # ∂/∂w_k
            lw[k] += a * rs[i]
            lww[k, np.arange(nu), np.arange(nu)] += a ** 2
            if k >= 1:  # w_{k−1} is part of z_k (for k = 0 it is a constant)
                b = -self.c_smooth * sech2[k - 1]
                lz[k, wz] += b * rs[i]
                lzz[k, nx + np.arange(nu), nx + np.arange(nu)] += b ** 2
                lwz[k, np.arange(nu), nx + np.arange(nu)] += a * b
        return lz, lzz, lw, lww, lwz


def _backward(A, Bw, lz, lzz, lw, lww, lwz, mu: float):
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
        # Levenberg damping of the torque step. (Tassa et al.'s state regularisation, adding
        # μ_x Bᵀ B to Q_ww and μ_x Bᵀ A to Q_wz to shrink the feedback gains, was measured on the
        # benchmark cycle: with μ_x = 1e-3 it stalled at 1.31 cm where none reached 0.77 cm.)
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

    The start must be exactly the trajectory handed in: the walker is open-loop unstable, and
    clipping a saturated torque by even 0.1 % of its limit (arctanh of ±0.999) was measured to
    turn a 2.06 cm tracked cycle into a 10 cm start. Torques at their limits keep a vanishing
    gradient and stay there."""
    return np.arctanh(np.clip(y, -1.0 + 1e-15, 1.0 - 1e-15))


def _linear_step(A, Bw, kff, Kfb, dz0):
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


def refine(physics, config, x0, U, meas, mask, idx, scaler, *, iterations: int,
           x_guess=None, u_before=None, progress=None):
    """iLQR refinement of a whole tracked trajectory.

    x0 [42] initial state; U [T, 15] (N m) the torques to start from (e.g. the windows');
    meas [T+1, M, 3] (m, 0 where masked), mask [T+1, M]; idx [M] model marker indices; scaler:
    gaitdrake.track.shooting._Scaler over the whole trajectory; iterations: Jacobian evaluations at most;
    x_guess [42] or None: when given, the initial state is optimised too, as in the first
    shooting window: x0 = x_guess + b ⊙ tanh(a) (b = config.s0_q_bound / s0_v_bound) with the
    prior w_s0 · mean tanh(a)², starting from the a that gives the x0 passed; when None, x0 is
    fixed. u_before [15] (N m) or None: the torque before step 0 (smoothness across a seam);
    progress: optional callable(iteration, cost) for a progress display.
    Returns (X [T+1, 42], U [T, 15] (N m), cost history, converged): converged = an iteration
    lowered the cost by less than config.ftol (relative), or no damping found a descent step.
    """
    obj = _Objective(physics, config, x0, meas, mask, idx, scaler, u_before)
    L, lim = obj.L, obj.lim
    nx = L.nx
    free = x_guess is not None
    if free:
        bound = np.concatenate([np.full(L.nq, config.s0_q_bound), np.full(L.nv, config.s0_v_bound)])
        a = _atanh((np.asarray(x0) - x_guess) / bound)
        c0 = math.sqrt(config.w_s0 / nx)
        x_of = lambda a_: x_guess + bound * np.tanh(a_)  # noqa: E731
        prior = lambda a_: float(np.sum((c0 * np.tanh(a_)) ** 2))  # noqa: E731
        obj.x0 = x_of(a)
    else:
        prior = lambda a_: 0.0  # noqa: E731
        a = None
    W = _atanh(np.asarray(U) / lim)
    first = obj.simulate(W)
    if first is None:
        raise DivergenceError("track refine: the starting torques make the simulation diverge")
    X = first[0]
    cost = obj.cost(X, W) + prior(a)
    history, converged, mu = [cost], iterations == 0, MU_START
    for it in range(iterations):
        _, A, Bu = physics.step_jacobians(X[:-1], lim * np.tanh(W))
        Bw = Bu * (lim * (1.0 - np.tanh(W) ** 2))[:, None, :]
        model = obj.quadratic_model(X, W)
        accepted = False
        while mu <= MU_MAX and not accepted:
            back = _backward(A, Bw, *model, mu)
            if back is None:
                mu *= 10.0
                continue
            kff, Kfb, (d1, d2), (Vz, Vzz) = back
            da, dz0 = None, np.zeros(nx + L.nu)
            if free:  # minimise V_0(D δa) + prior over δa, D = ∂x0/∂a (diagonal)
                D = bound * (1.0 - np.tanh(a) ** 2)
                Jp = c0 * (1.0 - np.tanh(a) ** 2)
                g = D * Vz[:nx] + Jp * (c0 * np.tanh(a))
                H = D[:, None] * Vzz[:nx, :nx] * D[None, :] + np.diag(Jp ** 2)
                da = -np.linalg.solve(H + mu * np.diag(np.diag(H) + 1e-12), g)
                d1 += da @ g
                d2 += 0.5 * da @ H @ da
                dz0[:nx] = D * da
            dW = _linear_step(A, Bw, kff, Kfb, dz0)
            box = min(1.0, MAX_DA / max(np.abs(da).max(), 1e-300)) if da is not None else 1.0
            for alpha in (box * f for f in ALPHAS):
                a_new = None if da is None else a + alpha * da
                x0_new = None if da is None else x_of(a_new)
                expected = -2.0 * (alpha * d1 + alpha ** 2 * d2)  # cost = r·r: twice the model's
                best = None
                # Two trial rollouts of the same step: through the feedback (robust over long
                # unstable horizons) and open loop (the dense Gauss-Newton step, which the
                # feedback's nonlinear corrections can spoil on short ones); the better is kept.
                for cand in (obj.simulate(W + alpha * kff, Kfb, X, W, x0=x0_new),
                             obj.simulate(W + np.clip(alpha * dW, -MAX_DW, MAX_DW), x0=x0_new)):
                    if cand is None:
                        continue
                    c = obj.cost(*cand) + prior(a_new)
                    if best is None or c < best[0]:
                        best = (c, cand)
                if best is None:
                    continue
                new, trial = best
                if new < cost and (expected <= 0 or (cost - new) >= 1e-4 * expected):
                    accepted = True
                    break
            if not accepted:
                mu *= 10.0
        if not accepted:
            converged = True  # no descent at any damping: a (local) minimum
            break
        mu = max(mu / 3.0, MU_MIN)
        X, W = trial
        if free:
            a = a_new
            obj.x0 = X[0].copy()
        drop = cost - new
        cost = new
        history.append(cost)
        if progress is not None:
            progress(it, cost)
        if drop <= config.ftol * (cost + drop):
            converged = True
            break
    return X, lim * np.tanh(W), history, converged


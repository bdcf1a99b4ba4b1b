"""Jacobian-based tracking: Gauss-Newton shooting windows and multiple shooting (Drake NLP).

Both use the bridge's exact step Jacobians (`Physics.step_jacobians`: A = ∂x_{k+1}/∂x_k,
Bu = ∂x_{k+1}/∂u_k) and the analytic marker Jacobians of `MarkerKinematics`, so they see the
curvature of the least-squares tracking problem instead of only its gradient.

Gauss-Newton shooting (`gauss_newton_window`, TrackConfig.optimizer = "gauss-newton"): the same
parameters and loss as gaitdrake.track.shooting's torch shooting, written as residuals r(θ) with the exact
Jacobian J = ∂r/∂θ from the forward sensitivities S_{k+1} = A_k S_k + Bu_k ∂u_k/∂θ, minimised by
Levenberg-Marquardt. Trial points are evaluated by the cheap double simulation; Jacobians
(AutoDiffXd) only at accepted points. Differences from the torch loss: the power term is squared
(u q̇)² instead of |u q̇| (least squares needs a smooth residual), and the scaling (α, β, γ) is
refitted at every evaluation and held fixed inside each linearisation (variable projection: at
the optimal scaling, its own gradient contribution vanishes).
"""
from __future__ import annotations

import math

import numpy as np

from gaitdrake.errors import DivergenceError
from gaitdrake.body.skeleton import MarkerKinematics

CM2 = 1e-4  # (1 cm)² in m², as in gaitdrake.track.shooting
MAX_STEP = 0.3  # largest change of a tanh-space parameter per Gauss-Newton step


def scaled_markers(fk, layout, X, idx, scaler, meas, mask, context=None, jacobian=False):
    """Simulated markers after the linear scaling, with the scaling's exact Jacobian in q.

    fk: MarkerKinematics; X [R, 42] states; idx [M] model marker indices; scaler: a
    gaitdrake.track.shooting._Scaler, fitted on (these rows, meas [R, M, 3], mask [R, M]) and `context`.
    Returns x̂ [R, M, 3] (m), (α, β, γ) [3] each, and with jacobian ∂x̂/∂q [R, M, 3, 21] at that
    scaling held fixed (variable projection), else None: ∂x̂/∂q = α (J_m − J_fb) + β J_fb.
    """
    import torch

    nq = layout.nq
    if jacobian:
        pj = [fk.positions_and_jacobian(x[:nq]) for x in X]
        p = np.array([a[0] for a in pj])[:, idx]
    else:
        p = np.array([fk.positions(x[:nq]) for x in X])[:, idx]
    fb = X[:, layout.base_xyz_q]
    with torch.no_grad():
        _, abg = scaler(torch.from_numpy(p), torch.from_numpy(fb), torch.from_numpy(meas),
                        torch.from_numpy(mask), context)
    al, be, ga = (np.asarray(v, dtype=np.float64) for v in abg)
    x_hat = al * (p - fb[:, None]) + be * fb[:, None] + ga
    if not jacobian:
        return x_hat, (al, be, ga), None
    J_fb = np.zeros((3, nq))
    J_fb[np.arange(3), layout.base_xyz_q] = 1.0
    Jm = np.array([a[1] for a in pj])[:, idx]  # [R, M, 3, 21]
    return x_hat, (al, be, ga), al[:, None] * (Jm - J_fb) + be[:, None] * J_fb


def limit_violation(skeleton, qj: np.ndarray) -> np.ndarray:
    """qj [..., 15] joint angles (rad) -> signed violation of the joint limits (rad, 0 inside)."""
    return np.maximum(qj - skeleton.joint_upper, 0) - np.maximum(skeleton.joint_lower - qj, 0)


class _Residuals:
    """Residuals of one window and their Jacobian. See gauss_newton_window for the arguments."""

    def __init__(self, physics, config, x_start, meas, mask, idx, scaler, context, free_s0, u_before):
        sk = physics.skeleton
        self.physics, self.config, self.sk, self.L = physics, config, sk, sk.layout
        self.fk = MarkerKinematics(sk)
        self.x_start, self.meas, self.mask = x_start, meas, mask
        self.idx = np.asarray(idx)
        self.scaler, self.context, self.free_s0, self.u_before = scaler, context, free_s0, u_before
        self.bound = np.concatenate([np.full(self.L.nq, config.s0_q_bound),
                                     np.full(self.L.nv, config.s0_v_bound)])
        self.lim = sk.torque_limit
        self.W = meas.shape[0] - 1
        self.off = self.L.nx if free_s0 else 0  # θ = [a (first window only), w.ravel()]
        self.P = self.off + self.W * self.L.nu
        self.rows = np.arange(0 if free_s0 else 1, self.W + 1)

    def unpack(self, theta):
        a = theta[:self.off] if self.free_s0 else np.zeros(self.L.nx)
        w = theta[self.off:].reshape(self.W, self.L.nu)
        x0 = self.x_start + self.bound * np.tanh(a)
        return x0, self.lim * np.tanh(w), a, w

    def simulate(self, theta):
        """Double rollout -> X [W+1, 42], U [W, 15], or None if the simulation diverges."""
        x0, U, _, _ = self.unpack(theta)
        try:
            X = self.physics.simulate(x0[None], U[None])[0].x
        except DivergenceError:
            return None
        return (X, U) if np.isfinite(X).all() else None

    def sensitivities(self, theta):
        """X [W+1, 42], U [W, 15] and S = ∂X/∂θ [W+1, 42, P] from the exact step Jacobians."""
        x0, U, a, w = self.unpack(theta)
        L, nu = self.L, self.L.nu
        S = np.zeros((self.W + 1, L.nx, self.P))
        if self.free_s0:
            S[0, :, :L.nx] = np.diag(self.bound * (1 - np.tanh(a) ** 2))
        du_dw = self.lim * (1 - np.tanh(w) ** 2)  # [W, 15]
        X = np.empty((self.W + 1, L.nx))
        X[0] = x0
        for k in range(self.W):
            xn, A, Bu = self.physics.step_jacobians(X[k][None], U[k][None])
            X[k + 1] = xn[0]
            S[k + 1] = A[0] @ S[k]
            c = self.off + k * nu
            S[k + 1, :, c:c + nu] += Bu[0] * du_dw[k]
        return X, U, S

    def __call__(self, X, U, theta, S=None):
        """Residual vector r (cost = r·r) and, when S is given, J = ∂r/∂θ [len(r), P]."""
        L, cfg, nu = self.L, self.config, self.L.nu
        jac = S is not None
        meas, mask = self.meas[self.rows], self.mask[self.rows]
        x_hat, _, Jx = scaled_markers(self.fk, L, X[self.rows], self.idx, self.scaler, meas, mask,
                                      self.context, jacobian=jac)
        cm = math.sqrt(cfg.w_marker / CM2 / max(1, int(mask.sum())))
        res = [cm * (x_hat - meas)[mask].ravel()]
        un = U / self.lim
        ct = math.sqrt(cfg.w_torque / un.size)
        res.append(ct * un.ravel())
        du = np.diff(un, axis=0)
        if self.u_before is not None:
            du = np.concatenate([un[:1] - self.u_before / self.lim, du])
        cs = math.sqrt(cfg.w_smooth / max(1, du.size))
        res.append(cs * du.ravel())
        vj = X[1:, L.nq + L.joint_v]
        cp = math.sqrt(cfg.w_power / un.size)
        res.append(cp * (un * vj).ravel())
        qj = X[:, L.joint_q]
        viol = limit_violation(self.sk, qj)
        cl = math.sqrt(cfg.w_limits / viol.size)
        res.append(cl * viol.ravel())
        if self.free_s0:
            a = self.unpack(theta)[2]
            c0 = math.sqrt(cfg.w_s0 / L.nx)
            res.append(c0 * np.tanh(a))
        r = np.concatenate(res)
        if not jac:
            return r, None
        # marker rows: ∂x̂/∂q through S_q
        Jr = np.einsum("rmcq,rqp->rmcp", Jx, S[self.rows, :L.nq])[mask].reshape(-1, self.P) * cm
        w = self.unpack(theta)[3]
        dun = (1 - np.tanh(w) ** 2)  # ∂(u/τ_max)/∂w [W, 15]
        W, off = self.W, self.off
        Jt = np.zeros((W * nu, self.P))
        Jt[np.arange(W * nu), off + np.arange(W * nu)] = dun.ravel()
        Jsm = np.zeros((du.shape[0], nu, self.P))
        k0 = 1 if self.u_before is not None else 0  # row k of du is un[k - k0 + 1] − un[k - k0]
        for k in range(du.shape[0]):
            i = k - k0  # index of the earlier torque (−1: the previous window's, a constant)
            Jsm[k, np.arange(nu), off + (i + 1) * nu + np.arange(nu)] = dun[i + 1]
            if i >= 0:
                Jsm[k, np.arange(nu), off + i * nu + np.arange(nu)] = -dun[i]
        Jpw = un[:, :, None] * S[1:, L.nq + L.joint_v]  # [W, 15, P]
        Jpw[np.arange(W)[:, None], np.arange(nu)[None], off + np.arange(W * nu).reshape(W, nu)] \
            += dun * vj
        Jl = S[:, L.joint_q] * (viol != 0)[..., None]
        blocks = [Jr, ct * Jt, cs * Jsm.reshape(-1, self.P), cp * Jpw.reshape(-1, self.P),
                  cl * Jl.reshape(-1, self.P)]
        if self.free_s0:
            J0 = np.zeros((L.nx, self.P))
            J0[np.arange(L.nx), np.arange(L.nx)] = c0 * (1 - np.tanh(a) ** 2)
            blocks.append(J0)
        J = np.concatenate(blocks)
        return r, J


def gauss_newton_window(physics, config, x_start, u_init, meas, mask, idx, scaler, context,
                        free_s0: bool, u_before):
    """Levenberg-Marquardt on one shooting window; arguments and return as
    gaitdrake.track.shooting._shoot_window: x_start [42], u_init [W, 15] (N m), meas [W+1, M, 3] (m),
    mask [W+1, M], idx [M] model marker indices, scaler, context (the scaling fit's other frames),
    free_s0, u_before [15] or None -> (X [W+1, 42], U [W, 15], cost history, converged).

    config.iterations bounds the number of Jacobian evaluations; converged = an accepted step
    lowered the cost by less than config.ftol (relative), or the gradient vanished.
    """
    R = _Residuals(physics, config, x_start, meas, mask, idx, scaler, context, free_s0, u_before)
    w0 = np.arctanh(np.clip(u_init / R.lim, -0.99, 0.99)).ravel()
    theta = np.concatenate([np.zeros(R.off), w0])
    first = R.simulate(theta)
    if first is None:
        raise DivergenceError("track: the warm-start torques make the simulation diverge")
    r, _ = R(*first, theta)
    cost = float(r @ r)
    history, converged, lam = [cost], config.iterations == 0, 1e-2
    for _ in range(config.iterations):
        X, U, S = R.sensitivities(theta)
        r, J = R(X, U, theta, S)
        cost = float(r @ r)
        H, g = J.T @ J, J.T @ r
        if np.abs(g).max() < 1e-12:
            converged = True
            break
        d = np.diag(H).copy()
        accepted = False
        for _ in range(10):
            step = np.linalg.solve(H + lam * (d + 1e-6 * d.mean() + 1e-12) * np.eye(R.P), -g)
            # A trust box in θ: the tanh maps saturate beyond |θ| ~ 2, where a long first step
            # would strand a parameter on its bound with a vanishing gradient.
            step[:R.off] *= min(1.0, MAX_STEP / max(np.abs(step[:R.off]).max(initial=0.0), 1e-300))
            step = np.clip(step, -3 * MAX_STEP, 3 * MAX_STEP)
            trial = R.simulate(theta + step)
            new = float(np.sum(R(*trial, theta + step)[0] ** 2)) if trial is not None else math.inf
            if new < cost:
                accepted, lam = True, max(lam / 3.0, 1e-9)
                break
            lam *= 5.0
        if not accepted:
            converged = True  # no descent left at any damping: a (local) minimum
            break
        theta = theta + step
        history.append(new)
        if cost - new <= config.ftol * cost:
            converged = True
            break
    X, U = R.simulate(theta)
    return X, U, history, converged


def defect_function(physics):
    """The multiple-shooting defect z = [x_k (42), u_k (15), x_{k+1} (42)] -> [42], for
    MathematicalProgram.AddConstraint: w ⊙ (x_{k+1} − f(x_k, u_k)) in double, and in AutoDiffXd
    with the gradient w ⊙ [−A, −Bu, I] ∂z from Physics.step_jacobians.

    Velocity rows are weighted by w = dt (m/s -> m): they hold contact-stiffness terms ~dt k/m,
    hundreds of times the position rows', which left SNOPT's basis ill-conditioned (its exit 44).
    """
    import torch
    from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff

    L = physics.skeleton.layout
    nx, nu = L.nx, L.nu
    row = np.concatenate([np.ones(L.nq), np.full(L.nv, physics.skeleton.dt)])

    def defect(z):
        if z.dtype != object:
            with torch.no_grad():
                f = physics.step(torch.from_numpy(z[None, :nx]),
                                 torch.from_numpy(z[None, nx:nx + nu]))[0].numpy()
            return row * (z[nx + nu:] - f)
        v, G = ExtractValue(z).ravel(), ExtractGradient(z)
        f, A, Bu = physics.step_jacobians(v[None, :nx], v[None, nx:nx + nu])
        D = row[:, None] * np.hstack([-A[0], -Bu[0], np.eye(nx)])
        return InitializeAutoDiff(row * (v[nx + nu:] - f[0]), D @ G).ravel()
    return defect


def multiple_shooting_window(physics, config, x_start, u_init, meas, mask, idx, scaler, context,
                             free_s0: bool, u_before):
    """Multiple shooting of one window as a Drake MathematicalProgram, solved by SNOPT (IPOPT
    when SNOPT is unavailable). Arguments and return as gauss_newton_window.

    Decision variables X_0..X_W [42] and U_0..U_{W−1} [15] (bounded by the torque limits; X_0 by
    s0_q_bound/s0_v_bound around x_start when free, else fixed); defect constraints
    X_{k+1} − f(X_k, U_k) = 0 with gradient [−A, −Bu, I] from Physics.step_jacobians; the cost is
    the Gauss-Newton window's r·r (markers through MarkerKinematics' Jacobian, torque,
    smoothness, squared power, s0 prior) with the scaling fitted once to the warm start over the
    whole trial and held fixed, and the joint limits as bounds. config.iterations × 10 is SNOPT's
    major-iteration limit (an SQP iteration is one linearisation of every defect, like one
    Gauss-Newton iteration, but SNOPT needs many more of them). The returned X is re-simulated
    from X_0 with the optimal U, so it is physically consistent even if some defect is left.
    """
    import torch
    from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
    from pydrake.solvers import IpoptSolver, MathematicalProgram, SnoptSolver, SolverOptions

    sk, L, cfg = physics.skeleton, physics.skeleton.layout, config
    W, nx, nu, nq = u_init.shape[0], L.nx, L.nu, L.nq
    lim = sk.torque_limit
    X_init = physics.simulate(x_start[None], u_init[None])[0].x
    R = _Residuals(physics, config, x_start, meas, mask, idx, scaler, context, free_s0, u_before)
    fk = MarkerKinematics(sk)
    rows = R.rows
    p0 = np.array([fk.positions(X_init[k, :nq])[R.idx] for k in rows])
    with torch.no_grad():
        _, abg = scaler(torch.from_numpy(p0), torch.from_numpy(X_init[rows][:, L.base_xyz_q]),
                        torch.from_numpy(meas[rows]), torch.from_numpy(mask[rows]), context)
    al, be, ga = (np.asarray(v, dtype=np.float64) for v in abg)
    J_fb = np.zeros((3, nq))
    J_fb[np.arange(3), L.base_xyz_q] = 1.0
    cm2 = cfg.w_marker / CM2 / max(1, int(mask[rows].sum()))

    prog = MathematicalProgram()
    X = prog.NewContinuousVariables(W + 1, nx, "x")
    U = prog.NewContinuousVariables(W, nu, "u")
    bound = R.bound if free_s0 else np.zeros(nx)
    prog.AddBoundingBoxConstraint(x_start - bound, x_start + bound, X[0])
    for k in range(W):
        prog.AddBoundingBoxConstraint(-lim, lim, U[k])
    for k in range(1, W + 1):
        prog.AddBoundingBoxConstraint(sk.joint_lower, sk.joint_upper, X[k, L.joint_q])

    defect = defect_function(physics)

    def marker_cost(k):
        m = mask[k]

        def cost(q):
            ad = q.dtype == object
            qv = ExtractValue(q).ravel() if ad else q
            p, Jp = fk.positions_and_jacobian(qv)
            p, Jp = p[R.idx][m], Jp[R.idx][m]
            fb = qv[L.base_xyz_q]
            r = al * (p - fb) + be * fb + ga - meas[k][m]
            c = cm2 * float(np.sum(r * r))
            if not ad:
                return c
            Jx = al[:, None] * (Jp - J_fb) + be[:, None] * J_fb
            g = 2 * cm2 * np.einsum("mc,mcq->q", r, Jx)
            return InitializeAutoDiff(np.array([c]), g[None] @ ExtractGradient(q))[0, 0]
        return cost

    for k in range(W):
        prog.AddConstraint(defect, np.zeros(nx), np.zeros(nx),
                           np.concatenate([X[k], U[k], X[k + 1]]), description=f"defect_{k}")
    for k in rows:
        if mask[k].any():
            prog.AddCost(marker_cost(k), X[k, :nq], description=f"markers_{k}")
    D = np.diag(1.0 / lim ** 2)
    ct2, cs2 = cfg.w_torque / (W * nu), cfg.w_smooth / max(1, (W - 1 + (u_before is not None)) * nu)
    cp2 = cfg.w_power / (W * nu)
    for k in range(W):
        prog.AddQuadraticCost(2 * ct2 * D, np.zeros(nu), U[k])
        if k + 1 < W:
            prog.AddQuadraticCost(2 * cs2 * np.block([[D, -D], [-D, D]]), np.zeros(2 * nu),
                                  np.concatenate([U[k], U[k + 1]]))

        def power(z):  # cp² Σ (u/τ_max · q̇)², z = [u (15), joint rates of the next state (15)]
            ad = z.dtype == object
            zv = ExtractValue(z).ravel() if ad else z
            a, b = zv[:nu] / lim, zv[nu:]
            c = cp2 * float(np.sum((a * b) ** 2))
            if not ad:
                return c
            g = np.concatenate([2 * cp2 * a * b * b / lim, 2 * cp2 * a * a * b])
            return InitializeAutoDiff(np.array([c]), g[None] @ ExtractGradient(z))[0, 0]
        prog.AddCost(power, np.concatenate([U[k], X[k + 1, nq + L.joint_v]]))
    if u_before is not None:
        prog.AddQuadraticCost(2 * cs2 * D, -2 * cs2 * D @ u_before, U[0])
    if free_s0:
        B2 = np.diag(cfg.w_s0 / nx / R.bound ** 2)
        prog.AddQuadraticCost(2 * B2, -2 * B2 @ x_start, X[0])

    guess = np.zeros(prog.num_vars())
    prog.SetDecisionVariableValueInVector(X, X_init, guess)
    prog.SetDecisionVariableValueInVector(U, u_init, guess)

    def window_cost(x0, U_):  # the Gauss-Newton window's r·r, comparable across methods
        a = np.arctanh(np.clip((x0 - x_start) / R.bound, -1 + 1e-12, 1 - 1e-12))
        w = np.arctanh(np.clip(U_ / lim, -1 + 1e-12, 1 - 1e-12)).ravel()
        X_ = physics.simulate(x0[None], U_[None])[0].x
        r = R(X_, U_, np.concatenate([a if free_s0 else np.zeros(0), w]))[0]
        return X_, float(r @ r)

    initial = window_cost(x_start, u_init)[1]
    snopt = SnoptSolver()
    solver = snopt if snopt.available() and snopt.enabled() else IpoptSolver()
    options = SolverOptions()
    if solver is snopt:
        options.SetOption(snopt.solver_id(), "Major iterations limit", 10 * max(1, cfg.iterations))
        options.SetOption(snopt.solver_id(), "Major optimality tolerance", 1e-5)
        options.SetOption(snopt.solver_id(), "Superbasics limit", 5000)
    else:
        options.SetOption(solver.solver_id(), "max_iter", 10 * max(1, cfg.iterations))
    result = solver.Solve(prog, guess, options)
    U_opt = np.clip(result.GetSolution(U), -lim, lim)
    x0 = result.GetSolution(X[0])
    X_sim, final = window_cost(x0, U_opt)
    return X_sim, U_opt, [initial, final], bool(result.is_success())

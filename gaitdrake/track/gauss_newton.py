"""Gauss-Newton shooting of one tracking window, by Levenberg-Marquardt on exact Jacobians.

The window's parameters θ are the tanh-space torques w_k (u_k = τ_max ⊙ tanh(w_k)) and, for the
first window, the initial state's tanh-space parameter a (x_0 = x_start + b ⊙ tanh(a)). Its
residuals r(θ) are those of gaitdrake.track.objective; their Jacobian J = ∂r/∂θ comes from the
objective's Jacobian blocks and the forward sensitivities S_{k+1} = A_k S_k + Bu_k ∂u_k/∂θ of the
bridge's exact step Jacobians (`Physics.step_jacobians`: A = ∂x_{k+1}/∂x_k, Bu = ∂x_{k+1}/∂u_k).
Trial points are evaluated by the cheap double simulation; Jacobians (AutoDiffXd) only at
accepted points.
"""
from __future__ import annotations

import math

import numpy as np

from gaitdrake.errors import DivergenceError
from gaitdrake.track.objective import Objective, s0_bound

# Largest change of a tanh-space parameter per step: the tanh maps saturate beyond |θ| ~ 2, where
# a long first step would strand a parameter on its bound with a vanishing gradient. The initial
# state's parameters are scaled to MAX_STEP together, every other one is clipped at 3 MAX_STEP.
MAX_STEP = 0.3


class WindowProblem:
    """The least-squares problem of one window.

    physics: a gaitdrake.physics.bridge.Physics; config: a TrackConfig; x_start [42] the window's
    initial state (its guess when free_s0); meas [W+1, M, 3] (m, frame 0 = x_start's), mask
    [W+1, M]; idx [M] model marker indices; scaler, context: the scaling (see
    gaitdrake.track.objective.Scaler); free_s0: optimise the initial state too (its markers are
    then scored); u_before [15] (N m) or None: the torque before the window (smoothness across
    the seam). θ = [a (42, free_s0 only), w.ravel() (W·15)], P = len(θ).
    """

    def __init__(self, physics, config, x_start, meas, mask, idx, scaler, context, free_s0: bool,
                 u_before):
        sk = physics.skeleton
        self.physics, self.L = physics, sk.layout
        self.objective = Objective(sk, config, meas, mask, idx, scaler, context=context,
                                   u_before=u_before, first_row=0 if free_s0 else 1)
        self.rows = self.objective.rows
        self.x_start, self.free_s0 = x_start, free_s0
        self.bound = s0_bound(self.L, config)
        self.lim = sk.torque_limit
        self.W = meas.shape[0] - 1
        self.off = self.L.nx if free_s0 else 0
        self.P = self.off + self.W * self.L.nu

    def unpack(self, theta):
        """θ -> (x_0 [42], W [W, 15] tanh-space torques, a [42])."""
        a = theta[:self.off] if self.free_s0 else np.zeros(self.L.nx)
        w = theta[self.off:].reshape(self.W, self.L.nu)
        return self.x_start + self.bound * np.tanh(a), w, a

    def torques(self, theta) -> np.ndarray:
        """U [W, 15] (N m)."""
        return self.lim * np.tanh(self.unpack(theta)[1])

    def simulate(self, theta):
        """Double rollout -> X [W+1, 42], or None if the simulation diverges."""
        x0 = self.unpack(theta)[0]
        try:
            X = self.physics.simulate(x0[None], self.torques(theta)[None])[0].x
        except DivergenceError:
            return None
        return X if np.isfinite(X).all() else None

    def sensitivities(self, theta):
        """X [W+1, 42] and S = ∂X/∂θ [W+1, 42, P] from the exact step Jacobians."""
        x0, w, a = self.unpack(theta)
        L, nu = self.L, self.L.nu
        U = self.lim * np.tanh(w)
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
        return X, S

    def residuals(self, X, theta, S=None):
        """Residual vector r (cost = r·r; the markers only where measured) and, when S is given,
        J = ∂r/∂θ [len(r), P]."""
        _, w, a = self.unpack(theta)
        obj = self.objective
        if S is None:
            parts, blocks = obj.residuals(X, w), None
        else:
            parts, blocks = obj.residuals(X, w, jacobian=True)
        scored = obj.mask[self.rows]
        r = [parts["marker"][scored].ravel()] + [parts[k].ravel() for k in
                                                 ("torque", "smooth", "power", "limits")]
        if self.free_s0:
            r.append(obj.prior(a))
        r = np.concatenate(r)
        if S is None:
            return r, None
        return r, np.concatenate(self._jacobian(X, S, blocks, a, scored))

    def _jacobian(self, X, S, blocks, a, scored) -> list:
        """The rows of J, block by block, in the order of the residual vector."""
        L, W, nu, off, P = self.L, self.W, self.L.nu, self.off, self.P
        cols = off + np.arange(W * nu).reshape(W, nu)  # θ index of w_k,j
        Jr = np.einsum("rmcq,rqp->rmcp", blocks["marker_q"], S[self.rows, :L.nq])[scored]
        Jt = np.zeros((W, nu, P))
        Jt[np.arange(W)[:, None], np.arange(nu)[None], cols] = blocks["torque_w"]
        ds = blocks["smooth_w"]
        k0 = self.objective.smooth_first
        Jsm = np.zeros((W - k0, nu, P))
        for i, k in enumerate(range(k0, W)):  # stage k: w_k against w_{k−1}
            Jsm[i, np.arange(nu), cols[k]] = ds[k]
            if k >= 1:  # w_{−1} is the previous window's torque, a constant
                Jsm[i, np.arange(nu), cols[k - 1]] = -ds[k - 1]
        Jpw = blocks["power_v"][:, :, None] * S[1:, L.nq + L.joint_v]
        Jpw[np.arange(W)[:, None], np.arange(nu)[None], cols] += blocks["power_w"]
        Jl = S[:, L.joint_q] * blocks["limits_q"][..., None]
        rows = [Jr.reshape(-1, P)] + [b.reshape(-1, P) for b in (Jt, Jsm, Jpw, Jl)]
        if self.free_s0:
            J0 = np.zeros((L.nx, P))
            J0[np.arange(L.nx), np.arange(L.nx)] = self.objective.prior_jacobian(a)
            rows.append(J0)
        return rows

    def cost(self, theta) -> float:
        """r·r at θ (inf when the simulation diverges)."""
        X = self.simulate(theta)
        return math.inf if X is None else float(np.sum(self.residuals(X, theta)[0] ** 2))


def _damped_step(problem, H, g, lam):
    """The Levenberg-Marquardt step −(H + λ D)⁻¹ g, boxed (MAX_STEP)."""
    d = np.diag(H).copy()
    step = np.linalg.solve(H + lam * (d + 1e-6 * d.mean() + 1e-12) * np.eye(problem.P), -g)
    off = problem.off
    step[:off] *= min(1.0, MAX_STEP / max(np.abs(step[:off]).max(initial=0.0), 1e-300))
    return np.clip(step, -3 * MAX_STEP, 3 * MAX_STEP)


def gauss_newton_window(physics, config, x_start, u_init, meas, mask, idx, scaler, context,
                        free_s0: bool, u_before):
    """Levenberg-Marquardt on one shooting window (arguments as WindowProblem; u_init [W, 15]
    (N m) the torques to start from) -> (X [W+1, 42], U [W, 15] (N m), cost history, converged).

    config.iterations bounds the number of Jacobian evaluations; converged = an accepted step
    lowered the cost by less than config.ftol (relative), the gradient vanished, or no damping
    found a descent step (a local minimum).
    """
    R = WindowProblem(physics, config, x_start, meas, mask, idx, scaler, context, free_s0, u_before)
    w0 = np.arctanh(np.clip(u_init / R.lim, -0.99, 0.99)).ravel()
    theta = np.concatenate([np.zeros(R.off), w0])
    X = R.simulate(theta)
    if X is None:
        raise DivergenceError("track: the warm-start torques make the simulation diverge")
    r = R.residuals(X, theta)[0]
    history, converged, lam = [float(r @ r)], config.iterations == 0, 1e-2
    for _ in range(config.iterations):
        X, S = R.sensitivities(theta)
        r, J = R.residuals(X, theta, S)
        cost = float(r @ r)
        H, g = J.T @ J, J.T @ r
        if np.abs(g).max() < 1e-12:
            converged = True
            break
        for _ in range(10):
            step = _damped_step(R, H, g, lam)
            new = R.cost(theta + step)
            if new < cost:
                lam = max(lam / 3.0, 1e-9)
                break
            lam *= 5.0
        else:
            converged = True
            break
        theta = theta + step
        history.append(new)
        if cost - new <= config.ftol * cost:
            converged = True
            break
    return R.simulate(theta), R.torques(theta), history, converged

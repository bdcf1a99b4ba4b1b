"""The tracking objective: residuals of a simulated trajectory against measured markers, and their
Jacobian blocks. The Gauss-Newton shooting windows (gaitdrake.track.gauss_newton) and the
whole-trial iLQR refinement (gaitdrake.track.ilqr) both minimise it.

A trajectory is its states X [T+1, 42] and tanh-space torques W [T, 15] (u_k = τ_max ⊙ tanh(w_k),
always within the torque limits). The cost is r·r over the residual blocks

    marker:     √(w_marker / (N · 1 cm²)) m_k ⊙ (x̂_k − x_k)   over the N measured (frame, marker)
                                                           pairs of the scored frames
    torque:     √(w_torque / (T·15)) tanh(w_k)
    smooth:     √(w_smooth / (n·15)) (tanh(w_k) − tanh(w_{k−1}))   n = T − 1, or T when the torque
                                                           before step 0 is given (a window seam)
    power:      √(w_power / (T·15)) tanh(w_k) ⊙ q̇_joint,k+1
    limits:     √(w_limits / ((T+1)·15)) (joint-limit violation of q_k, rad)
    saturation: √(w_saturation / (T·15)) sign(w_k) (|w_k| − 3)₊   (only where enabled)

and, for a free initial state x_0 = x_guess + b ⊙ tanh(a), the prior √(w_s0 / 42) tanh(a).
The marker errors are measured in cm so that the cost is O(1). x̂ are the simulated markers after
the linear scaling of gaitdrake.body.scaling (`Scaler`), refitted at every evaluation and held
fixed inside each linearisation (variable projection: at the optimal scaling its own gradient
contribution vanishes). The saturation term pulls torques back from deep in the tanh saturation,
where a torque sits at its limit with no gradient left (tanh'(5) = 2e-4).
"""
from __future__ import annotations

import math

import numpy as np
import torch

from gaitdrake.body import scaling
from gaitdrake.body.skeleton import MarkerKinematics

CM2 = 1e-4  # (1 cm)² in m²
W_SAT = 3.0  # |w| beyond which the saturation term acts (tanh(3) = 0.995: at the limit in effect)


def s0_bound(layout, config) -> np.ndarray:
    """b [42]: the largest change of the initial state from its guess, s0_q_bound (rad or m) on
    the positions and s0_v_bound (rad/s or m/s) on the velocities."""
    return np.concatenate([np.full(layout.nq, config.s0_q_bound), np.full(layout.nv, config.s0_v_bound)])


def limit_violation(skeleton, qj: np.ndarray) -> np.ndarray:
    """qj [..., 15] joint angles (rad) -> signed violation of the joint limits (rad, 0 inside)."""
    return np.maximum(qj - skeleton.joint_upper, 0) - np.maximum(skeleton.joint_lower - qj, 0)


class Scaler:
    """The scaling of the simulated markers: the identity, or gaitdrake.body.scaling.fit.

    A window alone is too short to determine (α, β, γ) (the pelvis barely moves on some axes
    within 0.2 s, so β and γ trade off wildly), so the fit spans the whole trial: the frames
    being scored, plus `context` = (before, after), each None or a (p_sim, p_fb, meas, mask)
    tuple of other frames (the committed simulated frames before a window, the IK's model markers
    after it).
    """

    def __init__(self, enabled: bool):
        self.enabled = enabled

    def __call__(self, p_sim, p_fb, meas, mask, context=None):
        """p_sim [T, M, 3], p_fb [T, 3], meas [T, M, 3], mask [T, M] (tensors)
        -> x̂ [T, M, 3] and (α, β, γ) [3] each."""
        if not self.enabled:
            one = torch.ones(3, dtype=p_sim.dtype)
            return p_sim, (one, one, torch.zeros(3, dtype=p_sim.dtype))
        before, after = context or (None, None)
        groups = [c for c in (before, (p_sim, p_fb, meas, mask), after) if c is not None]
        p_all, fb_all, m_all, k_all = (torch.cat([g[i] for g in groups]) for i in range(4))
        a, b, g = scaling.fit(p_all[None], fb_all[None], m_all[None], k_all[None])
        x_hat = scaling.apply(p_sim[None], p_fb[None], a, b, g)[0]
        return x_hat, (a[0], b[0], g[0])


def scaled_markers(fk, layout, X, idx, scaler, meas, mask, context=None, jacobian=False):
    """Simulated markers after the linear scaling, with the scaling's exact Jacobian in q.

    fk: MarkerKinematics; X [R, 42] states; idx [M] model marker indices; scaler: a Scaler, fitted
    on (these rows, meas [R, M, 3], mask [R, M]) and `context`. Returns x̂ [R, M, 3] (m),
    (α, β, γ) [3] each, and with jacobian ∂x̂/∂q [R, M, 3, 21] at that scaling held fixed
    (variable projection), else None: ∂x̂/∂q = α (J_m − J_fb) + β J_fb.
    """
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


class Objective:
    """The tracking objective of one trajectory of T steps (module docstring).

    skeleton: the gaitdrake.body.skeleton.Skeleton simulated; config: a TrackConfig (its w_*
    weights); meas [T+1, M, 3] (m, 0 where masked), mask [T+1, M] bool; idx [M] model marker
    indices; scaler: a Scaler; context: the scaling fit's other frames (see Scaler);
    u_before [15] (N m) or None: the torque before step 0 (smoothness across a window seam);
    first_row: the first frame whose markers are scored (1 when x_0 is fixed by an earlier
    window: its markers are not this trajectory's to fit); saturation: include the saturation
    term (w_saturation).
    """

    def __init__(self, skeleton, config, meas, mask, idx, scaler, *, context=None, u_before=None,
                 first_row: int = 0, saturation: bool = False):
        self.sk, self.L = skeleton, skeleton.layout
        self.fk = MarkerKinematics(skeleton)
        self.meas, self.mask = meas, mask
        self.idx, self.scaler, self.context = np.asarray(idx), scaler, context
        self.lim = skeleton.torque_limit
        self.T = T = meas.shape[0] - 1
        self.rows = slice(first_row, T + 1)  # the scored frames
        nu = self.L.nu
        self.u_prev = None if u_before is None else np.asarray(u_before) / self.lim
        # row i of the smoothness residual is stage k = i + smooth_first: w_k against w_{k−1}
        self.smooth_first = 0 if u_before is not None else 1
        n_smooth = (T - 1 + (u_before is not None)) * nu
        self.c_marker = math.sqrt(config.w_marker / CM2 / max(1, int(mask[self.rows].sum())))
        self.c_torque = math.sqrt(config.w_torque / (T * nu))
        self.c_smooth = math.sqrt(config.w_smooth / max(1, n_smooth))
        self.c_power = math.sqrt(config.w_power / (T * nu))
        self.c_limits = math.sqrt(config.w_limits / ((T + 1) * nu))
        self.c_saturation = math.sqrt(config.w_saturation / (T * nu)) if saturation else None
        self.c_prior = math.sqrt(config.w_s0 / self.L.nx)

    def residuals(self, X: np.ndarray, W: np.ndarray, jacobian: bool = False):
        """The residual blocks of (X [T+1, 42], W [T, 15]) as a dict (module docstring):
        "marker" [R, M, 3] (the scored frames; 0 where masked), "torque" [T, 15], "smooth"
        [n, 15], "power" [T, 15], "limits" [T+1, 15], and "saturation" [T, 15] when enabled.
        With jacobian, also their Jacobian blocks (`blocks`)."""
        L, r = self.L, self.rows
        x_hat, _, Jx = scaled_markers(self.fk, L, X[r], self.idx, self.scaler, self.meas[r],
                                      self.mask[r], self.context, jacobian=jacobian)
        un = np.tanh(W)
        du = np.diff(un, axis=0)
        if self.u_prev is not None:
            du = np.concatenate([un[:1] - self.u_prev, du])
        parts = {
            "marker": self.c_marker * (x_hat - self.meas[r]) * self.mask[r][..., None],
            "torque": self.c_torque * un,
            "smooth": self.c_smooth * du,
            "power": self.c_power * un * X[1:, L.nq + L.joint_v],
            "limits": self.c_limits * limit_violation(self.sk, X[:, L.joint_q]),
        }
        if self.c_saturation is not None:
            parts["saturation"] = self.c_saturation * np.sign(W) * np.maximum(np.abs(W) - W_SAT, 0.0)
        return (parts, self.blocks(X, W, Jx, parts)) if jacobian else parts

    def blocks(self, X: np.ndarray, W: np.ndarray, Jx: np.ndarray, parts: dict) -> dict:
        """The non-zero Jacobian blocks of the residuals, per time step (each residual depends on
        one or two stages only):

        "marker_q" [R, M, 3, 21]: ∂marker_k/∂q_k (Jx: ∂x̂/∂q of the scored frames);
        "limits_q" [T+1, 15]: ∂limits_k/∂q_joint,k (diagonal);
        "torque_w", "saturation_w" [T, 15]: ∂/∂w_k (diagonal);
        "smooth_w" [T, 15]: row k is ∂smooth/∂w_k of stage k; the same row at stage k + 1, negated,
            is its derivative in w_k as the earlier torque (see smooth_first);
        "power_v" [T, 15]: ∂power_k/∂q̇_joint,k+1; "power_w" [T, 15]: ∂power_k/∂w_k (diagonal).
        """
        sech2 = 1.0 - np.tanh(W) ** 2  # ∂tanh(w)/∂w
        blocks = {
            "marker_q": self.c_marker * self.mask[self.rows][..., None, None] * Jx,
            "limits_q": (parts["limits"] != 0) * self.c_limits,
            "torque_w": self.c_torque * sech2,
            "smooth_w": self.c_smooth * sech2,
            "power_v": self.c_power * np.tanh(W),
            "power_w": self.c_power * X[1:, self.L.nq + self.L.joint_v] * sech2,
        }
        if self.c_saturation is not None:
            blocks["saturation_w"] = self.c_saturation * (np.abs(W) > W_SAT)
        return blocks

    def cost(self, X: np.ndarray, W: np.ndarray) -> float:
        """r·r over the residual blocks of (X, W) (without the initial-state prior)."""
        return float(sum(np.sum(v ** 2) for v in self.residuals(X, W).values()))

    def prior(self, a: np.ndarray) -> np.ndarray:
        """The initial-state prior's residual [42] at tanh-space parameter a [42]."""
        return self.c_prior * np.tanh(a)

    def prior_jacobian(self, a: np.ndarray) -> np.ndarray:
        """∂prior/∂a [42] (diagonal)."""
        return self.c_prior * (1 - np.tanh(a) ** 2)

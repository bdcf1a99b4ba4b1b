"""Trajectory-optimization tracking: the initial state and torques whose simulation best fits a trial.

Direct shooting through the differentiable contact simulator (`gaitdrake.physics.bridge.Physics.step`,
exact VJP): over a window of W steps from state s₀ we optimise

    s₀ = s_ik + b ⊙ tanh(a)          (bounded around the inverse-kinematics guess; first window only)
    u_k = τ_max ⊙ tanh(w_k)          (always within the torque limits, gradients stay smooth)

to minimise, with x̂ the simulated markers after the linear scaling of `gaitdrake.body.scaling`,

    w_marker · mean‖x̂ − x‖² / (1 cm)²  +  w_torque · mean (u/τ_max)²
    + w_power · mean |u ⊙ q̇_joint| / τ_max  +  w_smooth · mean (Δu/τ_max)²
    + w_limits · mean (joint-limit violation in rad)² + w_s0 · mean tanh(a)²,

by Levenberg-Marquardt on the exact Jacobians (default, gaitdrake.track.multiple_shooting), or by L-BFGS
(strong Wolfe line search) or Adam through the torch VJP. Long trials are tracked as a sequence of windows,
each starting from the state the previous one committed; a window optimises `overlap` extra steps
it does not commit, so that its last committed velocities are chosen with their consequences in
view. The torques start from an explicit PD controller toward the IK joint trajectory, which on its
own usually lands within a few centimetres. The windows are greedy, so the whole trajectory is
then refined by iterative LQR on the same objective (gaitdrake.track.ilqr, refine_iterations).

Entry points: `track_trial(Trial)` (resampling, gait-cycle selection) and `track_markers(p_WM,
mask, names)` at the physics rate; both return a `TrackResult`.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from gaitdrake.errors import ConfigError, DataError, DivergenceError
from gaitdrake.io.records import Rollout, Trial
from gaitdrake.body.skeleton import MARKERS, Skeleton

METHODS = ("shooting", "multiple-shooting")
OPTIMIZERS = ("gauss-newton", "lbfgs", "adam")
MIN_FIRST_FRAME_MARKERS = 7  # 7 markers x 3 coordinates >= 21 DoF: the initial pose is determined
CM2 = 1e-4  # (1 cm)² in m²: marker errors are measured in cm² so the loss is O(1)


@dataclass(frozen=True)
class TrackConfig:
    """How to track a trial.

    method: "shooting" (windowed direct shooting) or "multiple-shooting" (per window, a Drake
        MathematicalProgram with defect constraints solved by SNOPT, gaitdrake.track.multiple_shooting).
    iterations: per window: Gauss-Newton Jacobian evaluations, L-BFGS iterations (5 per chunk),
        Adam steps, or a tenth of SNOPT's major iterations for multiple shooting.
    window: steps per shooting window; overlap: extra look-ahead steps optimised but not committed.
        Measured on one synthetic gait cycle (benchmarks/track.py, windows alone): 20/20 ->
        1.60 cm, 20/40 -> 2.27 cm, 10/30 -> 1.68 cm; 30 iterations 1.55 cm (74 s against 48 s);
        IK over the whole trial rather than the cut 1.91 cm; a second pass of windows 1.53 cm.
    lead_in: steps tracked before the selected gait cycles (track_trial), neither returned nor
        scored. 0 by default: 20 made the same cycle worse (3.60 cm) in the one run measured.
    w_*: loss weights (the module docstring has each term's normalisation). w_torque 0.1 and
        w_smooth 10 (were 1e-3 and 1e-2, which fitted two corpus windows no better and made
        torques jump by 0.45-0.73 τ_max RMS per step, beyond imitation by gaitdrake.vae.warmstart).
        w_s0 pulls s₀ toward its guess, mean ((s₀ − s_ik)/bound)²: contact makes some initial
        velocities (a planted foot's ankles) nearly invisible in the markers. w_saturation
        (refinement only, gaitdrake.track.ilqr): pulls tanh-space torques back from beyond
        |w| = 3, where a torque is frozen at its limit with no gradient left (7 % of the
        entries sat at |w| > 5 in a raw-loss fit of corpus Synth01, which it took from 1.10 to
        0.96 cm).
    s0_q_bound: max |q₀ − q_ik| (rad for angles, m for the pelvis position);
    s0_v_bound: max |v₀ − v_ik| (rad/s, m/s).
    kp: gain of the PD warm start (N m/rad); the model's implicit joint damping supplies the D term.
    fit_scaling: fit the per-axis scaling (α, β, γ) of gaitdrake.body.scaling to the result; False
        compares raw simulated markers (right for data made by our own simulator).
    scaling_in_loss: with fit_scaling, also fit the scaling inside the optimisation (the
        seed model's decoder does; the default, which the amortisation gap and warm start need,
        as they track on a skeleton that is not the subject's); False optimises the raw markers
        and fits the scaling only to the result (on its own body, it keeps the optimiser from
        letting the pelvis fall sideways behind the scaling: see gaitdrake.track.presets).
    optimizer: "gauss-newton" (Levenberg-Marquardt on the exact step Jacobians,
        gaitdrake.track.multiple_shooting; the default: on 60 steps of a synthetic walk, windows of 20 + 10,
        it reached 0.84 cm in 53 s where L-BFGS reached 1.20 cm in 122 s), "lbfgs" (torch, strong Wolfe line search, through the
        VJP) or "adam"; lr: Adam's learning rate.
    ftol: a window (or the refinement) has converged when an iteration lowers its loss by less
        than ftol (relative).
    refine_iterations: after the windows, iterations of the whole-trial iLQR refinement
        (gaitdrake.track.ilqr: the same objective over the whole trial, the initial state free
        as in the first window); 0 turns it off. The windows are greedy, so drift builds up
        across them: on one gait cycle of six synthetic trials it took the windows' mean 2.27
        cm to 1.16 cm (16-28 iterations, ~40-60 s more per cycle; README).
    polish_iterations: with scaling_in_loss False (and fit_scaling), after the raw-loss
        refinement, iterations of a second refinement with the scaling in the loss: the
        physically held trajectory, fitted on the reported metric (on corpus Synth01, 80
        raw-loss refinement iterations left 1.14 cm and the polish 1.04 cm; it converges in 1-27
        iterations near its start). 0 (default) turns it off.
    """

    method: str = "shooting"
    iterations: int = 15
    window: int = 20
    overlap: int = 20
    lead_in: int = 0
    w_marker: float = 1.0
    w_torque: float = 0.1
    w_power: float = 1e-4
    w_smooth: float = 10.0
    w_limits: float = 1e3
    w_s0: float = 1e-2
    s0_q_bound: float = 0.05
    s0_v_bound: float = 0.5
    kp: float = 2000.0
    fit_scaling: bool = True
    optimizer: str = "gauss-newton"
    lr: float = 0.05
    ftol: float = 1e-4
    refine_iterations: int = 30
    scaling_in_loss: bool = True
    polish_iterations: int = 0
    w_saturation: float = 0.0

    def __post_init__(self):
        if self.method not in METHODS:
            raise ConfigError(f"track method {self.method!r}: expected one of {METHODS}")
        if self.optimizer not in OPTIMIZERS:
            raise ConfigError(f"track optimizer {self.optimizer!r}: expected one of {OPTIMIZERS}")
        if (self.iterations < 0 or self.window < 1 or self.overlap < 0 or self.lead_in < 0
                or self.refine_iterations < 0 or self.polish_iterations < 0):
            raise ConfigError("track iterations, refine_iterations, polish_iterations, overlap and "
                              "lead_in must be >= 0, window >= 1")
        for name in ("w_marker", "w_torque", "w_power", "w_smooth", "w_limits", "w_s0",
                     "w_saturation", "s0_q_bound",
                     "s0_v_bound", "kp", "lr", "ftol"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"track {name} = {getattr(self, name)} must be >= 0")


@dataclass(frozen=True)
class TrackResult:
    """A tracked trial.

    rollout: the simulated trajectory (Rollout; markers scaled, `measured` = the data, NaN where
        masked); marker_rmse_m: RMS over measured (frame, marker) pairs of the 3-D distance between
        simulated and measured markers (m); converged: the refinement stopped on `ftol` (or found
        no descent) before its iteration cap, or, without refinement, every window's optimizer
        did; seconds: wall time; scaling: (α, β, γ) [3] each;
    initial_rmse_m: the same RMSE for the warm-start (PD) torques replayed open loop from the IK
        initial state (for a single window, exactly the warm start before optimisation);
    history: per window, the loss after each iteration; method: which method made it;
    refine_history: the whole-trial refinement's cost after each iteration ([] without it);
    polish_history: the same for the polishing refinement with the scaling in the loss
        (config.polish_iterations; [] without it).
    """

    rollout: Rollout
    marker_rmse_m: float
    converged: bool
    seconds: float
    scaling: tuple[np.ndarray, np.ndarray, np.ndarray]
    initial_rmse_m: float
    method: str
    history: list = field(default_factory=list)
    refine_history: list = field(default_factory=list)
    polish_history: list = field(default_factory=list)


# ---------------------------------------------------------------------------------- input checks

def check_markers(p_WM: np.ndarray, mask: np.ndarray, marker_names) -> tuple[np.ndarray, np.ndarray]:
    """Validate tracking input; returns p_WM [T+1, M, 3] (m, 0 where masked) and mask [T+1, M] bool.

    Raises DataError naming what is wrong: shapes, unknown marker names, too few frames, a first
    frame with too few markers to pose the skeleton, non-finite measured values.
    """
    p_WM = np.asarray(p_WM, dtype=np.float64)
    mask = np.asarray(mask, dtype=bool)
    if p_WM.ndim != 3 or p_WM.shape[2] != 3:
        raise DataError(f"track: markers must be [T, M, 3], got shape {p_WM.shape}")
    if mask.shape != p_WM.shape[:2]:
        raise DataError(f"track: mask shape {mask.shape} != markers shape {p_WM.shape[:2]}")
    if len(marker_names) != p_WM.shape[1]:
        raise DataError(f"track: {len(marker_names)} marker names for {p_WM.shape[1]} markers")
    unknown = [n for n in marker_names if n not in MARKERS]
    if unknown:
        raise DataError(f"track: marker(s) {unknown} are not on the model (known: {MARKERS})")
    if len(set(marker_names)) != len(marker_names):
        raise DataError("track: duplicate marker names")
    if p_WM.shape[0] < 2:
        raise DataError(f"track: need at least 2 frames (one step), got {p_WM.shape[0]}")
    if not mask.any():
        raise DataError("track: every marker is masked in every frame; nothing to track")
    if mask[0].sum() < MIN_FIRST_FRAME_MARKERS:
        raise DataError(f"track: the first frame has {int(mask[0].sum())} measured markers; "
                        f"posing the initial state needs at least {MIN_FIRST_FRAME_MARKERS}")
    if not np.isfinite(p_WM[mask]).all():
        bad = np.argwhere(mask & ~np.isfinite(p_WM).all(axis=2))[0]
        raise DataError(f"track: non-finite position of measured marker {marker_names[bad[1]]} "
                        f"at frame {bad[0]}")
    return np.where(mask[..., None], p_WM, 0.0), mask


# ------------------------------------------------------------------------ initial guess

def ik_states(skeleton: Skeleton, p_WM: np.ndarray, mask: np.ndarray, marker_names) -> np.ndarray:
    """Initial guess from gaitdrake.body.ik: p_WM [T, M, 3] (m), mask [T, M] at the physics rate ->
    x_ik [T, 42] = [q, v] (smoothed IK angles and their generalized velocities)."""
    from gaitdrake.body.ik import solve_ik

    res = solve_ik(np.where(mask[..., None], p_WM, np.nan), mask, 1.0 / skeleton.dt, skeleton,
                   marker_names=tuple(marker_names))
    return np.concatenate([res.q, res.v], axis=1)


# ------------------------------------------------------------------------------ the shooting

def pd_warm_start(physics, x0: np.ndarray, x_ref: np.ndarray, kp: float) -> np.ndarray:
    """Explicit PD toward a reference. x0 [42], x_ref [W+1, 42] -> u [W, 15] (N m, clipped).

    u_k = kp (q_ref,k+1 − q_k) + d q̇_ref,k: aiming at the next frame removes one step of lag, and
    the feed-forward d q̇_ref cancels the model's implicit joint damping d, which otherwise drags
    the joints behind a moving reference.
    """
    import torch

    sk = physics.skeleton
    L = sk.layout
    d = sk.damping_v()[L.joint_v]  # [15] N m s/rad
    x = x0.copy()
    us = []
    with torch.no_grad():
        for k in range(len(x_ref) - 1):
            u = kp * (x_ref[k + 1, L.joint_q] - x[L.joint_q]) + d * x_ref[k, L.nq + L.joint_v]
            u = np.clip(u, -0.95 * sk.torque_limit, 0.95 * sk.torque_limit)
            x = physics.step(torch.from_numpy(x[None]), torch.from_numpy(u[None]))[0].numpy()
            if not np.isfinite(x).all():
                raise DivergenceError(f"track: PD warm start diverged at step {k}")
            us.append(u)
    return np.array(us).reshape(-1, L.nu)


class _Scaler:
    """Scaling inside the loss: identity, or gaitdrake.body.scaling.fit over the whole trial.

    A window alone is too short to determine (α, β, γ) (the pelvis barely moves on some axes
    within 0.2 s, so β and γ trade off wildly), so the fit always spans the whole trial: the
    committed simulated frames before the window and the IK model markers after it (`context`).
    """

    def __init__(self, enabled: bool):
        self.enabled = enabled
        if enabled:
            from gaitdrake.body import scaling
            self.scaling = scaling

    def __call__(self, p_sim, p_fb, meas, mask, context=None):
        """p_sim [T, M, 3], p_fb [T, 3], meas [T, M, 3], mask [T, M] (tensors); context = (before,
        after), each None or such a 4-tuple of other frames -> x̂ [T, M, 3] and (α, β, γ) [3] each.
        """
        import torch

        if not self.enabled:
            one = torch.ones(3, dtype=p_sim.dtype)
            return p_sim, (one, one, torch.zeros(3, dtype=p_sim.dtype))
        before, after = context or (None, None)
        groups = [c for c in (before, (p_sim, p_fb, meas, mask), after) if c is not None]
        p_all, fb_all, m_all, k_all = (torch.cat([g[i] for g in groups]) for i in range(4))
        a, b, g = self.scaling.fit(p_all[None], fb_all[None], m_all[None], k_all[None])
        x_hat = self.scaling.apply(p_sim[None], p_fb[None], a, b, g)[0]
        return x_hat, (a[0], b[0], g[0])


def _shoot_window(physics, config: TrackConfig, x_start, u_init, meas, mask, idx, scaler,
                  context, free_s0: bool, u_before):
    """Optimise one window. x_start [42], u_init [W, 15], meas [W+1, M, 3] (frame 0 = x_start's),
    mask [W+1, M], idx [M] model indices of the trial's markers, context: the scaling fit's other
    frames (see _Scaler), u_before [15] or None (smoothness across the window seam). Returns (x [W+1, 42], u [W, 15], loss history, converged).
    """
    import torch

    sk = physics.skeleton
    L = sk.layout
    lim = torch.from_numpy(sk.torque_limit)
    lo, hi = torch.from_numpy(sk.joint_lower), torch.from_numpy(sk.joint_upper)
    bound = torch.from_numpy(np.concatenate([np.full(L.nq, config.s0_q_bound),
                                             np.full(L.nv, config.s0_v_bound)]))
    xs0 = torch.from_numpy(x_start)
    w = torch.atanh(torch.from_numpy(np.clip(u_init / sk.torque_limit, -0.99, 0.99))).requires_grad_()
    a = torch.zeros(L.nx, dtype=torch.float64, requires_grad=free_s0)
    meas_t, mask_t = torch.from_numpy(meas), torch.from_numpy(mask)
    jq = torch.from_numpy(L.joint_q)
    jv = torch.from_numpy(L.nq + L.joint_v)
    u_prev = None if u_before is None else torch.from_numpy(u_before)

    def rollout():
        x = xs0 + bound * torch.tanh(a) if free_s0 else xs0
        u = lim * torch.tanh(w)
        xs = [x]
        for k in range(u.shape[0]):
            xs.append(physics.step(xs[-1][None], u[k][None], t=k)[0])
        return torch.stack(xs), u

    def loss_fn():
        X, U = rollout()
        p = physics.markers(X[:, :L.nq])[:, idx]
        fb = X[:, L.base_xyz_q]
        rows = slice(0 if free_s0 else 1, None)  # a fixed start state's markers are not ours to fit
        x_hat, _ = scaler(p[rows], fb[rows], meas_t[rows], mask_t[rows], context)
        m = mask_t[rows].to(torch.float64)
        err = ((x_hat - meas_t[rows]) ** 2).sum(-1)
        marker = (err * m).sum() / m.sum().clamp(min=1.0) / CM2
        un = U / lim
        du = un[1:] - un[:-1]
        if u_prev is not None:
            du = torch.cat([(un[:1] - u_prev / lim), du])
        qj = X[:, jq]
        viol = torch.relu(qj - hi) + torch.relu(lo - qj)
        loss = (config.w_marker * marker + config.w_torque * (un ** 2).mean()
                + config.w_power * (un * X[1:, jv]).abs().mean()
                + config.w_limits * (viol ** 2).mean())
        if free_s0:
            loss = loss + config.w_s0 * (torch.tanh(a) ** 2).mean()
        if du.shape[0]:
            loss = loss + config.w_smooth * (du ** 2).mean()
        return loss, X, U

    params = [w, a] if free_s0 else [w]
    history, converged = [], config.iterations == 0
    if config.iterations:
        def closure():
            opt.zero_grad()
            loss = loss_fn()[0]
            if not torch.isfinite(loss):
                raise DivergenceError("track: the loss became non-finite during optimisation")
            loss.backward()
            history.append(float(loss.detach()))
            return loss

        if config.optimizer == "lbfgs":
            # step() runs up to `chunk` L-BFGS iterations (its line search needs the evaluation
            # budget of one call; the curvature memory persists across calls). Converged = a
            # chunk lowered the loss by less than ftol relative; the iteration cap is not.
            chunk = min(5, config.iterations)
            opt = torch.optim.LBFGS(params, lr=1.0, max_iter=chunk, max_eval=3 * chunk,
                                    history_size=20, line_search_fn="strong_wolfe",
                                    tolerance_grad=1e-12, tolerance_change=1e-14)
            done = 0
            while done < config.iterations:
                before = history[-1] if history else None
                opt.step(closure)
                done += chunk
                after = min(history)
                if before is not None and before - after <= config.ftol * abs(before):
                    converged = True
                    break
        else:
            opt = torch.optim.Adam(params, lr=config.lr)
            for _ in range(config.iterations):
                opt.step(closure)
                if len(history) > 1 and abs(history[-2] - history[-1]) < config.ftol * history[0]:
                    converged = True
                    break
    with torch.no_grad():
        final, X, U = loss_fn()
    history.append(float(final))
    return X.numpy(), U.numpy(), history, converged


def track_shooting(physics, p_WM: np.ndarray, mask: np.ndarray, marker_names,
                   config: TrackConfig = TrackConfig(), x_ik: np.ndarray | None = None,
                   keep: int | None = None, skip: int = 0, progress: bool = False) -> TrackResult:
    """Track markers window by window (direct shooting, or multiple shooting per window when
    config.method is "multiple-shooting"), then refine the whole trajectory
    (config.refine_iterations, gaitdrake.track.ilqr).

    p_WM: [T+1, M, 3] marker positions (m), one frame per physics step (rate 1/physics dt);
    mask: [T+1, M] True = measured; marker_names: [M] names from gaitdrake.body.skeleton.MARKERS;
    x_ik: optional [T+1, 42] IK states (computed here from the markers when None); skip, keep:
    return and score only steps skip .. skip+keep (default: all); the frames before serve as a
    lead-in (the IK's velocities are least reliable at the data's edge, and a poor initial
    velocity takes many steps to correct), the frames after as look-ahead; progress: show a
    progress bar (tqdm, on stderr) over the windows and refinement iterations.
    """
    import torch
    from tqdm import tqdm

    t_start = time.perf_counter()
    meas, mask = check_markers(p_WM, mask, marker_names)
    sk = physics.skeleton
    L = sk.layout
    idx = torch.from_numpy(np.array([MARKERS.index(n) for n in marker_names]))
    if x_ik is None:
        x_ik = ik_states(sk, meas, mask, marker_names)
    T = meas.shape[0] - 1
    n = T - skip if keep is None else min(keep, T - skip)
    if n < 1 or skip < 0:  # before any optimisation, not after it
        raise DataError(f"track: nothing to return from step {skip} of {T} (keep = {keep})")
    scaler = _Scaler(config.fit_scaling)  # for the returned markers and RMSE
    opt_scaler = _Scaler(config.fit_scaling and config.scaling_in_loss)  # inside the optimisation
    if config.method == "multiple-shooting":
        from gaitdrake.track.multiple_shooting import multiple_shooting_window as window_fn
    elif config.optimizer == "gauss-newton":
        from gaitdrake.track.multiple_shooting import gauss_newton_window as window_fn
    else:
        window_fn = _shoot_window
    x_all, u_all = [x_ik[0].copy()], []
    u_pd_all = []
    history, converged = [], True
    with torch.no_grad():  # the IK's model markers stand in for frames not yet tracked
        X_ik = torch.from_numpy(x_ik)
        ik_frames = (physics.markers(X_ik[:, :L.nq])[:, idx], X_ik[:, L.base_xyz_q],
                     torch.from_numpy(meas), torch.from_numpy(mask))
    committed = None  # (p_sim, p_fb, meas, mask) tensors of committed frames
    k0 = 0
    polish = config.polish_iterations if scaler.enabled and not opt_scaler.enabled else 0
    bar = tqdm(total=math.ceil(T / config.window) + config.refine_iterations + polish, desc="track",
               unit="it", disable=not progress, leave=False)
    while k0 < T:
        commit = min(config.window, T - k0)
        W = min(commit + config.overlap, T - k0)
        sl = slice(k0, k0 + W + 1)
        u_init = pd_warm_start(physics, x_all[-1], x_ik[sl], config.kp)
        u_pd_all.append(u_init[:commit])
        future = tuple(f[k0 + W + 1:] for f in ik_frames) if k0 + W < T else None
        X, U, hist, conv = window_fn(physics, config, x_all[-1], u_init, meas[sl], mask[sl],
                                     idx, opt_scaler, (committed, future), free_s0=(k0 == 0),
                                     u_before=u_all[-1] if u_all else None)
        history.append(hist)
        converged &= conv
        if k0 == 0:
            x_all[0] = X[0]
        new_from = 0 if committed is None else len(x_all)  # only new rows need their markers
        x_all.extend(X[1:commit + 1])
        u_all.extend(U[:commit])
        with torch.no_grad():
            Xn = torch.from_numpy(np.array(x_all[new_from:]))
            p_new, fb_new = physics.markers(Xn[:, :L.nq])[:, idx], Xn[:, L.base_xyz_q]
            if committed is not None:
                p_new, fb_new = torch.cat([committed[0], p_new]), torch.cat([committed[1], fb_new])
            committed = (p_new, fb_new, torch.from_numpy(meas[:len(x_all)]),
                         torch.from_numpy(mask[:len(x_all)]))
        k0 += commit
        bar.update()
    # whole-trial refinement, then (raw loss only) the polish on the reported metric
    histories = {"refine": [], "polish": []}
    for stage, stage_scaler, iterations in (("refine", opt_scaler, config.refine_iterations),
                                            ("polish", scaler, polish)):
        if iterations:
            from gaitdrake.track.ilqr import refine

            X, U, histories[stage], converged = refine(
                physics, config, x_all[0], np.array(u_all), meas, mask, idx.numpy(),
                stage_scaler, iterations=iterations, x_guess=x_ik[0],
                progress=lambda i, c: bar.update())
            x_all, u_all = list(X), list(U)
    bar.close()
    u = np.array(u_all)[skip:skip + n]
    meas, mask = meas[skip:skip + n + 1], mask[skip:skip + n + 1]
    rollout, rmse, scale = finish(physics, x_all[skip], u, meas, mask, marker_names, scaler,
                                  {"method": config.method, "optimizer": config.optimizer})
    pd = physics.simulate(x_ik[0][None], np.concatenate(u_pd_all)[:skip + n][None])[0]
    pd_x = pd.x[skip:]
    init_rmse = marker_rmse(_scaled(physics, pd_x, idx, meas, mask, scaler)[0], meas, mask)
    return TrackResult(rollout=rollout, marker_rmse_m=rmse, converged=bool(converged),
                       seconds=time.perf_counter() - t_start, scaling=scale,
                       initial_rmse_m=init_rmse, method=config.method, history=history,
                       refine_history=histories["refine"], polish_history=histories["polish"])


def marker_rmse(x_hat: np.ndarray, meas: np.ndarray, mask: np.ndarray) -> float:
    """RMS 3-D marker distance (m) over measured entries. x_hat, meas [T, M, 3]; mask [T, M]."""
    d2 = ((x_hat - meas) ** 2).sum(-1)[mask]
    return float(math.sqrt(d2.mean()))


def _scaled(physics, x: np.ndarray, idx, meas, mask, scaler):
    import torch

    with torch.no_grad():
        X = torch.from_numpy(np.asarray(x))
        p = physics.markers(X[:, :physics.skeleton.layout.nq])[:, torch.as_tensor(idx)]
        x_hat, abg = scaler(p, X[:, physics.skeleton.layout.base_xyz_q],
                            torch.from_numpy(meas), torch.from_numpy(mask))
    return x_hat.numpy(), tuple(np.asarray(v, dtype=np.float64).copy() for v in abg)


def finish(physics, x0: np.ndarray, u: np.ndarray, meas, mask, marker_names, scaler, meta):
    """Re-simulate (x0 [42], u [T, 15]) from scratch and build the tracked Rollout.

    Re-simulating guarantees the returned trajectory is exactly what the physics produces from
    the returned initial state and torques (no window seam can hide in it). Returns
    (Rollout, marker RMSE (m), (α, β, γ)).
    """
    idx = np.array([MARKERS.index(n) for n in marker_names])
    ro = physics.simulate(np.asarray(x0)[None], np.asarray(u)[None])[0]
    if not np.isfinite(ro.x).all():
        raise DivergenceError("track: the tracked torques make the simulation diverge")
    x_hat, abg = _scaled(physics, ro.x, idx, meas, mask, scaler)
    sk = physics.skeleton
    measured = np.where(mask[..., None], meas, np.nan)
    rollout = Rollout(x=ro.x, u=ro.u, contact_force=ro.contact_force,
                      contact_point=ro.contact_point, markers=x_hat, dt=sk.dt,
                      height_m=sk.subject.height_m, mass_kg=sk.subject.mass_kg,
                      marker_names=tuple(marker_names), measured=measured, meta=dict(meta))
    return rollout, marker_rmse(x_hat, meas, mask), abg


# ------------------------------------------------------------------------------ entry points

def track_markers(p_WM: np.ndarray, mask: np.ndarray, marker_names, *, physics=None,
                  config: TrackConfig = TrackConfig(), x_ik: np.ndarray | None = None,
                  keep: int | None = None, skip: int = 0, progress: bool = False) -> TrackResult:
    """Track markers sampled at the physics rate with `config.method`.

    p_WM [T+1, M, 3] (m), mask [T+1, M], marker_names [M]; physics: a gaitdrake.physics.bridge.Physics
    (a default in-process one for the reference subject when None); x_ik: optional IK states
    [T+1, 42]; skip, keep: return and score only steps skip .. skip+keep (see track_shooting).
    """
    own = physics is None
    if own:
        from gaitdrake.physics.bridge import Physics
        physics = Physics(workers=0)
    try:
        return track_shooting(physics, p_WM, mask, marker_names, config, x_ik=x_ik, keep=keep,
                              skip=skip, progress=progress)
    finally:
        if own:
            physics.close()


def track_trial(trial: Trial, *, physics=None, config: TrackConfig = TrackConfig(),
                cycles: int | None = None, progress: bool = False) -> TrackResult:
    """Track a measured Trial: resample to the physics time step, keep the first `cycles` gait
    cycles (all frames when None; up to `config.lead_in` frames before and `config.overlap`
    after them are tracked as lead-in and look-ahead but neither returned nor scored), and fit.

    physics: a gaitdrake.physics.bridge.Physics for the trial's subject (built from trial.height_m /
    trial.mass_kg, or the reference subject, when None); progress: show a progress bar. The
    result's rollout.meta records the frame range used.
    """
    from gaitdrake.body.skeleton import subject_of

    if trial.num_frames == 0:
        raise DataError(f"{trial.source or 'trial'}: no frames")
    own = physics is None
    if own:
        from gaitdrake.physics.bridge import Physics
        physics = Physics(subject_of(trial), workers=0)
    try:
        dt = physics.skeleton.dt
        if abs(trial.rate_hz * dt - 1.0) > 1e-9:
            from gaitdrake.data.cycles import resample
            trial = resample(trial, dt)
        first, last = 0, trial.num_frames - 1
        if cycles is not None:
            first, last = cycle_frames(trial, cycles)
        # frames around the cycles, when there are any, give the first window a lead-in and the
        # last one its look-ahead; neither is returned nor scored
        start = max(0, first - config.lead_in)
        end = min(trial.num_frames - 1, last + config.overlap)
        sl = slice(start, end + 1)
        result = track_markers(trial.p_WM[sl], trial.mask[sl], trial.marker_names,
                               physics=physics, config=config, keep=last - first,
                               skip=first - start, progress=progress)
        result.rollout.meta.update({"first_frame": first, "last_frame": last,
                                    "source": trial.source})
        return result
    finally:
        if own:
            physics.close()


def cycle_frames(trial: Trial, cycles: int) -> tuple[int, int]:
    """First and last frame spanning the first `cycles` gait cycles of `trial`.

    A gait cycle is a stride of gaitdrake.data.cycles.detect_cycles; consecutive strides of the side
    that strikes first are taken, so N cycles are N back-to-back strides of one foot. Raises
    DataError when the trial has fewer.
    """
    from gaitdrake.data.cycles import detect_cycles

    if cycles < 1:
        raise DataError(f"track: the number of cycles must be >= 1, got {cycles}")
    found = detect_cycles(trial)
    side = found[0].side if found else None
    same = [c for c in found if c.side == side]
    if len(same) < cycles:
        raise DataError(f"{trial.source or 'trial'}: asked for {cycles} gait cycle(s), found "
                        f"{len(same)} complete stride(s) of one foot")
    first = int(math.floor(same[0].start_s * trial.rate_hz + 1e-9))
    last = int(math.ceil(same[cycles - 1].end_s * trial.rate_hz - 1e-9))
    return max(0, first), min(trial.num_frames - 1, last)

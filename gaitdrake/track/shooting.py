"""Trajectory-optimisation tracking: the initial state and torques whose simulation best fits a trial.

Direct shooting through the contact simulator (gaitdrake.physics.bridge.Physics): over a window
of W steps from state s₀ we optimise

    s₀ = s_ik + b ⊙ tanh(a)          (bounded around the inverse-kinematics guess; first window only)
    u_k = τ_max ⊙ tanh(w_k)          (always within the torque limits, gradients stay smooth)

on the objective of gaitdrake.track.objective (markers after the linear scaling, torque,
smoothness, power, joint limits, the s₀ prior), by Levenberg-Marquardt on the simulator's exact
step Jacobians (gaitdrake.track.gauss_newton). Long trials are tracked as a sequence of windows,
each starting from the state the previous one committed; a window optimises `overlap` extra
steps it does not commit, so that its last committed velocities are chosen with their
consequences in view. The torques start from an explicit PD controller toward the IK joint
trajectory. The windows are greedy, so the whole trajectory is then refined by iterative LQR on
the same objective (gaitdrake.track.ilqr, refine_iterations).

Entry points: `track_trial(Trial)` (resampling, gait-cycle selection) and `track_markers(p_WM,
mask, names)` at the physics rate; both return a `TrackResult`.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from tqdm import tqdm

from gaitdrake.body.ik import solve_ik
from gaitdrake.body.skeleton import Skeleton, subject_of
from gaitdrake.data.cycles import detect_cycles, resample
from gaitdrake.errors import ConfigError, DataError, DivergenceError
from gaitdrake.io.markers import MARKERS
from gaitdrake.io.records import Rollout, Trial
from gaitdrake.physics.bridge import Physics
from gaitdrake.track.gauss_newton import gauss_newton_window
from gaitdrake.track.ilqr import refine
from gaitdrake.track.objective import Scaler

MIN_FIRST_FRAME_MARKERS = 7  # 7 markers x 3 coordinates >= 21 DoF: the initial pose is determined


@dataclass(frozen=True)
class TrackConfig:
    """How to track a trial.

    iterations: per window, the Levenberg-Marquardt iterations (Jacobian evaluations) at most.
    window: steps per shooting window; overlap: extra look-ahead steps optimised but not committed.
    lead_in: steps tracked before the selected gait cycles (track_trial), neither returned nor scored.
    w_*: the objective's weights (gaitdrake.track.objective has each term's normalisation).
        w_s0 pulls s₀ toward its guess, mean ((s₀ − s_ik)/bound)²: contact makes some initial
        velocities (a planted foot's ankles) nearly invisible in the markers. w_saturation
        (refinement only) pulls tanh-space torques back from beyond |w| = 3, where a torque is
        frozen at its limit with no gradient left.
    s0_q_bound: max |q₀ − q_ik| (rad for angles, m for the pelvis position);
    s0_v_bound: max |v₀ − v_ik| (rad/s, m/s).
    kp: gain of the PD warm start (N m/rad); the model's implicit joint damping supplies the D term.
    fit_scaling: fit the per-axis scaling (α, β, γ) of gaitdrake.body.scaling to the result; False
        compares raw simulated markers (right for data made by our own simulator).
    scaling_in_loss: with fit_scaling, also fit the scaling inside the optimisation (needed when
        tracking on a skeleton that is not the subject's, as the amortisation gap and the warm
        start do); False optimises the raw markers and fits the scaling only to the result (on
        its own body, this keeps the optimiser from letting the pelvis fall sideways behind the
        scaling: see gaitdrake.track.presets).
    ftol: a window (or the refinement) has converged when an iteration lowers its cost by less
        than ftol (relative).
    refine_iterations: after the windows, iterations of the whole-trial iLQR refinement
        (gaitdrake.track.ilqr: the same objective over the whole trial, the initial state free
        as in the first window); 0 turns it off. It removes the drift the greedy windows build up.
    polish_iterations: with scaling_in_loss False (and fit_scaling), after the raw-loss
        refinement, iterations of a second refinement with the scaling in the loss: the
        physically held trajectory, fitted on the reported metric. 0 turns it off.
    """

    iterations: int = 15
    window: int = 20  # steps
    overlap: int = 20  # steps
    lead_in: int = 0  # steps
    w_marker: float = 1.0
    w_torque: float = 0.1
    w_power: float = 1e-4
    w_smooth: float = 10.0
    w_limits: float = 1e3
    w_s0: float = 1e-2
    w_saturation: float = 0.0
    s0_q_bound: float = 0.05  # rad, m
    s0_v_bound: float = 0.5  # rad/s, m/s
    kp: float = 2000.0  # N m/rad
    fit_scaling: bool = True
    scaling_in_loss: bool = True
    ftol: float = 1e-4
    refine_iterations: int = 30
    polish_iterations: int = 0

    def __post_init__(self):
        if (self.iterations < 0 or self.window < 1 or self.overlap < 0 or self.lead_in < 0
                or self.refine_iterations < 0 or self.polish_iterations < 0):
            raise ConfigError("track iterations, refine_iterations, polish_iterations, overlap and "
                              "lead_in must be >= 0, window >= 1")
        for name in ("w_marker", "w_torque", "w_power", "w_smooth", "w_limits", "w_s0",
                     "w_saturation", "s0_q_bound", "s0_v_bound", "kp", "ftol"):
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
    history: per window, the cost after each iteration;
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

def ik_segments(skeleton: Skeleton, p_WM: np.ndarray, mask: np.ndarray,
                marker_names) -> tuple[np.ndarray, tuple[tuple[int, int], ...]]:
    """Initial guess from gaitdrake.body.ik: p_WM [T, M, 3] (m), mask [T, M] at the physics rate ->
    (x_ik [T, 42] = [q, v], the smoothed IK angles and their generalized velocities, NaN outside
    the analysed segments; the segments (start, stop) in frames, stop exclusive)."""
    res = solve_ik(np.where(mask[..., None], p_WM, np.nan), mask, 1.0 / skeleton.dt, skeleton,
                   marker_names=tuple(marker_names))
    return np.concatenate([res.q, res.v], axis=1), res.segments


def ik_states(skeleton: Skeleton, p_WM: np.ndarray, mask: np.ndarray, marker_names) -> np.ndarray:
    """ik_segments' states x_ik [T, 42] for markers that form one analysed segment; raises
    DataError naming the segments when the IK leaves any frame unanalysed (a gap: track a range
    inside one segment, as track_trial does)."""
    x_ik, segments = ik_segments(skeleton, p_WM, mask, marker_names)
    if not np.isfinite(x_ik).all():
        raise DataError(f"track: the markers do not form one analysed IK segment (segments "
                        f"{_frames_text(segments)} of frames 0-{len(x_ik) - 1}); track a range "
                        f"inside one")
    return x_ik


def _frames_text(segments) -> str:
    return ", ".join(f"{a}-{b - 1}" for a, b in segments) or "none"


# ------------------------------------------------------------------------------ the shooting

def pd_warm_start(physics, x0: np.ndarray, x_ref: np.ndarray, kp: float) -> np.ndarray:
    """Explicit PD toward a reference. x0 [42], x_ref [W+1, 42] -> u [W, 15] (N m, clipped).

    u_k = kp (q_ref,k+1 − q_k) + d q̇_ref,k: aiming at the next frame removes one step of lag, and
    the feed-forward d q̇_ref cancels the model's implicit joint damping d, which otherwise drags
    the joints behind a moving reference.
    """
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


def _marker_frames(physics, X: np.ndarray, idx) -> tuple:
    """Model markers [R, M, 3] and pelvis positions [R, 3] (tensors) of states X [R, 42]."""
    L = physics.skeleton.layout
    with torch.no_grad():
        Xt = torch.from_numpy(X)
        return physics.markers(Xt[:, :L.nq])[:, idx], Xt[:, L.base_xyz_q]


def _track_windows(physics, config: TrackConfig, x_ik, meas, mask, idx, scaler, bar):
    """Track window by window from the IK's initial state (gaitdrake.track.gauss_newton), each
    window scored with the scaling fitted over the whole trial: the frames committed so far and
    the IK's model markers for the frames not yet tracked.

    Returns (x [T+1, 42], u [T, 15], the PD warm-start torques [T, 15], per-window cost
    histories, every window converged)."""
    T = meas.shape[0] - 1
    x_all, u_all, u_pd_all = [x_ik[0].copy()], [], []
    history, converged = [], True
    ik_frames = _marker_frames(physics, x_ik, idx) + (torch.from_numpy(meas), torch.from_numpy(mask))
    committed = None  # (p_sim, p_fb, meas, mask) tensors of the committed frames
    k0 = 0
    while k0 < T:
        commit = min(config.window, T - k0)
        W = min(commit + config.overlap, T - k0)
        sl = slice(k0, k0 + W + 1)
        u_init = pd_warm_start(physics, x_all[-1], x_ik[sl], config.kp)
        u_pd_all.append(u_init[:commit])
        future = tuple(f[k0 + W + 1:] for f in ik_frames) if k0 + W < T else None
        X, U, hist, conv = gauss_newton_window(
            physics, config, x_all[-1], u_init, meas[sl], mask[sl], idx, scaler,
            (committed, future), free_s0=(k0 == 0), u_before=u_all[-1] if u_all else None)
        history.append(hist)
        converged &= conv
        if k0 == 0:
            x_all[0] = X[0]
        new_from = 0 if committed is None else len(x_all)  # only new rows need their markers
        x_all.extend(X[1:commit + 1])
        u_all.extend(U[:commit])
        p_new, fb_new = _marker_frames(physics, np.array(x_all[new_from:]), idx)
        if committed is not None:
            p_new, fb_new = torch.cat([committed[0], p_new]), torch.cat([committed[1], fb_new])
        committed = (p_new, fb_new, torch.from_numpy(meas[:len(x_all)]),
                     torch.from_numpy(mask[:len(x_all)]))
        k0 += commit
        bar.update()
    return np.array(x_all), np.array(u_all), np.concatenate(u_pd_all), history, converged


def _refinements(physics, config: TrackConfig, x_ik, X, U, meas, mask, idx, stages, bar):
    """Run the whole-trial refinements `stages` [(name, scaler, iterations)] one after the
    other (gaitdrake.track.ilqr.refine, the initial state free around the IK's). Returns
    (X, U, {name: cost history}, converged) with converged None when no stage ran."""
    histories, converged = {name: [] for name, _, _ in stages}, None
    for name, scaler, iterations in stages:
        if iterations:
            X, U, histories[name], converged = refine(
                physics, config, X[0], U, meas, mask, idx.numpy(), scaler,
                iterations=iterations, x_guess=x_ik[0], progress=lambda i, c: bar.update())
    return X, U, histories, converged


def track_shooting(physics, p_WM: np.ndarray, mask: np.ndarray, marker_names,
                   config: TrackConfig = TrackConfig(), x_ik: np.ndarray | None = None,
                   keep: int | None = None, skip: int = 0, progress: bool = False) -> TrackResult:
    """Track markers window by window, then refine the whole trajectory
    (config.refine_iterations, gaitdrake.track.ilqr).

    p_WM: [T+1, M, 3] marker positions (m), one frame per physics step (rate 1/physics dt);
    mask: [T+1, M] True = measured; marker_names: [M] names from gaitdrake.io.markers.MARKERS;
    x_ik: optional [T+1, 42] IK states (computed here from the markers when None); skip, keep:
    return and score only steps skip .. skip+keep (default: all); the frames before serve as a
    lead-in (the IK's velocities are least reliable at the data's edge, and a poor initial
    velocity takes many steps to correct), the frames after as look-ahead; progress: show a
    progress bar (tqdm, on stderr) over the windows and refinement iterations.
    """
    t_start = time.perf_counter()
    meas, mask = check_markers(p_WM, mask, marker_names)
    idx = torch.from_numpy(np.array([MARKERS.index(n) for n in marker_names]))
    if x_ik is None:
        x_ik = ik_states(physics.skeleton, meas, mask, marker_names)
    elif (np.shape(x_ik) != (meas.shape[0], physics.skeleton.layout.nx)
          or not np.isfinite(x_ik).all()):
        raise DataError(f"track: the IK states must be finite, of shape ({meas.shape[0]}, "
                        f"{physics.skeleton.layout.nx}); got {np.shape(x_ik)}")
    T = meas.shape[0] - 1
    n = T - skip if keep is None else min(keep, T - skip)
    if n < 1 or skip < 0:  # before any optimisation, not after it
        raise DataError(f"track: nothing to return from step {skip} of {T} (keep = {keep})")
    scaler = Scaler(config.fit_scaling)  # for the returned markers and RMSE
    opt_scaler = Scaler(config.fit_scaling and config.scaling_in_loss)  # inside the optimisation
    polish = config.polish_iterations if scaler.enabled and not opt_scaler.enabled else 0
    bar = tqdm(total=math.ceil(T / config.window) + config.refine_iterations + polish, desc="track",
               unit="it", disable=not progress, leave=False)
    X, U, u_pd, history, converged = _track_windows(physics, config, x_ik, meas, mask, idx,
                                                    opt_scaler, bar)
    # whole-trial refinement, then (raw loss only) the polish on the reported metric
    X, U, histories, refined = _refinements(
        physics, config, x_ik, X, U, meas, mask, idx,
        (("refine", opt_scaler, config.refine_iterations), ("polish", scaler, polish)), bar)
    bar.close()
    converged = converged if refined is None else refined
    u = U[skip:skip + n]
    meas, mask = meas[skip:skip + n + 1], mask[skip:skip + n + 1]
    rollout, rmse, scale = finish(physics, X[skip], u, meas, mask, marker_names, scaler)
    pd_x = physics.simulate(x_ik[0][None], u_pd[:skip + n][None])[0].x[skip:]
    init_rmse = marker_rmse(_scaled(physics, pd_x, idx, meas, mask, scaler)[0], meas, mask)
    return TrackResult(rollout=rollout, marker_rmse_m=rmse, converged=bool(converged),
                       seconds=time.perf_counter() - t_start, scaling=scale,
                       initial_rmse_m=init_rmse, history=history,
                       refine_history=histories["refine"], polish_history=histories["polish"])


def marker_rmse(x_hat: np.ndarray, meas: np.ndarray, mask: np.ndarray) -> float:
    """RMS 3-D marker distance (m) over measured entries. x_hat, meas [T, M, 3]; mask [T, M]."""
    d2 = ((x_hat - meas) ** 2).sum(-1)[mask]
    return float(math.sqrt(d2.mean()))


def _scaled(physics, x: np.ndarray, idx, meas, mask, scaler):
    with torch.no_grad():
        X = torch.from_numpy(np.asarray(x))
        p = physics.markers(X[:, :physics.skeleton.layout.nq])[:, torch.as_tensor(idx)]
        x_hat, abg = scaler(p, X[:, physics.skeleton.layout.base_xyz_q],
                            torch.from_numpy(meas), torch.from_numpy(mask))
    return x_hat.numpy(), tuple(np.asarray(v, dtype=np.float64).copy() for v in abg)


def finish(physics, x0: np.ndarray, u: np.ndarray, meas, mask, marker_names, scaler):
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
                      marker_names=tuple(marker_names), measured=measured, meta={})
    return rollout, marker_rmse(x_hat, meas, mask), abg


# ------------------------------------------------------------------------------ entry points

def track_markers(p_WM: np.ndarray, mask: np.ndarray, marker_names, *, physics=None,
                  config: TrackConfig = TrackConfig(), x_ik: np.ndarray | None = None,
                  keep: int | None = None, skip: int = 0, progress: bool = False) -> TrackResult:
    """Track markers sampled at the physics rate (track_shooting).

    p_WM [T+1, M, 3] (m), mask [T+1, M], marker_names [M]; physics: a gaitdrake.physics.bridge.Physics
    (a default in-process one for the reference subject when None); x_ik: optional IK states
    [T+1, 42]; skip, keep: return and score only steps skip .. skip+keep (see track_shooting).
    """
    own = physics is None
    if own:
        physics = Physics(workers=0)
    try:
        return track_shooting(physics, p_WM, mask, marker_names, config, x_ik=x_ik, keep=keep,
                              skip=skip, progress=progress)
    finally:
        if own:
            physics.close()


@dataclass(frozen=True)
class PreparedTrial:
    """A trial at the physics rate with its inverse kinematics: what every tracking start of it
    shares. x_ik [T, 42] (NaN outside the analysed segments); segments: (start, stop) frames."""

    trial: Trial
    x_ik: np.ndarray
    segments: tuple


def prepare_trial(trial: Trial, physics) -> PreparedTrial:
    """Resample `trial` to the physics time step and solve its IK over the whole trial
    (gaitdrake.body.ik: analysed segments between long marker gaps)."""
    if trial.num_frames == 0:
        raise DataError(f"{trial.source or 'trial'}: no frames")
    dt = physics.skeleton.dt
    if abs(trial.rate_hz * dt - 1.0) > 1e-9:
        trial = resample(trial, dt)
    x_ik, segments = ik_segments(physics.skeleton, trial.p_WM, trial.mask, trial.marker_names)
    return PreparedTrial(trial, x_ik, segments)


def track_trial(trial: Trial, *, physics=None, config: TrackConfig = TrackConfig(),
                cycles: int | None = None, progress: bool = False) -> TrackResult:
    """Track a measured Trial: prepare_trial (resampling, IK), then track_prepared.

    physics: a gaitdrake.physics.bridge.Physics for the trial's subject (built from trial.height_m /
    trial.mass_kg, or the reference subject, when None); progress: show a progress bar.
    """
    own = physics is None
    if own:
        physics = Physics(subject_of(trial), workers=0)
    try:
        return track_prepared(prepare_trial(trial, physics), physics=physics, config=config,
                              cycles=cycles, progress=progress)
    finally:
        if own:
            physics.close()


def track_prepared(prep: PreparedTrial, *, physics, config: TrackConfig = TrackConfig(),
                   cycles: int | None = None, progress: bool = False) -> TrackResult:
    """Keep the first `cycles` gait cycles of a prepared trial that lie inside one analysed
    segment (the longest segment when cycles is None; up to `config.lead_in` frames before and
    `config.overlap` after them, within the segment, are tracked as lead-in and look-ahead but
    neither returned nor scored), and fit. Only the trial's own markers, where measured
    (trial.mask), enter the fit.

    The result's rollout.meta records the frame range used ("first_frame", "last_frame", at the
    physics rate, and "t0_s", the time of the first returned frame), "segments" (the IK's, in
    physics-rate frames) and "source". Raises DataError (one line) when no cycle fits in a segment.
    """
    trial, x_ik, segments = prep.trial, prep.x_ik, prep.segments
    if cycles is not None:
        (first, last), (seg_a, seg_b) = cycle_frames(trial, cycles, segments)
    else:
        seg_a, seg_b = max(segments, key=lambda ab: ab[1] - ab[0])
        first, last = seg_a, seg_b - 1
    # frames around the cycles, when the segment has them, give the first window a lead-in
    # and the last one its look-ahead; neither is returned nor scored
    start = max(seg_a, first - config.lead_in)
    end = min(seg_b - 1, last + config.overlap)
    sl = slice(start, end + 1)
    result = track_markers(trial.p_WM[sl], trial.mask[sl], trial.marker_names,
                           physics=physics, config=config, x_ik=x_ik[sl], keep=last - first,
                           skip=first - start, progress=progress)
    result.rollout.meta.update({"first_frame": first, "last_frame": last,
                                "t0_s": first * physics.skeleton.dt,
                                "segments": [list(ab) for ab in segments],
                                "source": trial.source})
    return result


def _stride_runs(trial: Trial, cycles: int) -> list[tuple[int, int]]:
    """Every run of `cycles` consecutive strides of one foot (detect_cycles) as (first, last)
    frames, sorted by start (the earliest first, its side the one that strikes first on a tie)."""
    found = detect_cycles(trial)
    runs = []
    for side in dict.fromkeys(c.side for c in found):
        same = [c for c in found if c.side == side]
        for i in range(len(same) - cycles + 1):
            first = int(math.floor(same[i].start_s * trial.rate_hz + 1e-9))
            last = int(math.ceil(same[i + cycles - 1].end_s * trial.rate_hz - 1e-9))
            runs.append((max(0, first), min(trial.num_frames - 1, last)))
    return sorted(runs, key=lambda fl: fl[0])


def _plate_loaded_frames(trial: Trial) -> np.ndarray:
    """[T] bool: frames of `trial` at which some force plate is loaded (all False without plates)."""
    fp = trial.force_plates
    if fp is None or fp.grf.size == 0:
        return np.zeros(trial.num_frames, dtype=bool)
    idx = np.rint(trial.times() * fp.rate_hz).astype(int)
    inside = idx < fp.grf.shape[1]
    out = np.zeros(trial.num_frames, dtype=bool)
    out[inside] = fp.loaded[:, idx[inside]].any(axis=0)
    return out


def cycle_frames(trial: Trial, cycles: int, segments=None) -> tuple:
    """The first `cycles` back-to-back gait cycles of `trial` that lie inside one analysed
    segment.

    A gait cycle is a stride of gaitdrake.data.cycles.detect_cycles; N cycles are N consecutive
    strides of one foot. Of the runs that fit in a segment, the one with the most frames on a
    loaded force plate is taken (trial.force_plates; the earliest on a tie, so the first run
    without plates). segments: the IK's analysed (start, stop) frame ranges, stop exclusive
    (None: the whole trial is one).
    Returns ((first, last) frames, (start, stop) of the segment holding them). Raises DataError
    when the trial has fewer strides, or none of its runs fits inside one segment.
    """
    if cycles < 1:
        raise DataError(f"track: the number of cycles must be >= 1, got {cycles}")
    name = trial.source or "trial"
    runs = _stride_runs(trial, cycles)
    if not runs:
        n = max((sum(c.side == s for c in detect_cycles(trial)) for s in "lr"), default=0)
        raise DataError(f"{name}: asked for {cycles} gait cycle(s), found {n} complete "
                        f"stride(s) of one foot")
    segments = ((0, trial.num_frames),) if segments is None else tuple(segments)
    fits = [((first, last), (a, b)) for first, last in runs for a, b in segments
            if a <= first and last < b]
    if fits:
        on_plates = _plate_loaded_frames(trial)
        return max(fits, key=lambda f: on_plates[f[0][0]:f[0][1] + 1].sum())  # first of the max
    dt = 1.0 / trial.rate_hz
    raise DataError(f"{name}: no run of {cycles} gait cycle(s) lies inside one analysed IK "
                    f"segment (segments {', '.join(f'{a * dt:.2f}-{(b - 1) * dt:.2f} s' for a, b in segments)};"
                    f" cycles start at {', '.join(f'{f * dt:.2f}' for f, _ in runs)} s)")

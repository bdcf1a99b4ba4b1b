"""Inverse kinematics: marker trajectories -> joint trajectories q(t), q̇, q̈ on the skeleton.

Per frame, weighted marker least squares within the joint limits,
    min_q  Σ_m w_m ‖p_WM(q) − p̂_WM‖²   s.t.  joint_lower ≤ q_joint ≤ joint_upper,
solved by Gauss-Newton: each step is a box-constrained QP in Δq (the analytic marker Jacobian of
`MarkerKinematics`, a small Levenberg damping, a trust box) solved through Drake
MathematicalProgram with Clarabel. The program is built once and its coefficients updated.
Each frame is warm-started from the previous solution. Masked (NaN) markers are skipped frame by
frame, and markers the trial lacks altogether are simply never used.

Segments: a frame is analysable when enough markers are visible (`marker_needs`: at least
`MIN_PELVIS_MARKERS` pelvis markers, or all the pelvis markers the trial has, and at least
`MIN_VISIBLE_MARKERS` model markers, or all the trial has, but never fewer than 3). Runs of analysable frames joined
across gaps of at most `max_gap_s` form the analysed segments; IK starts afresh at each segment's
first frame (standing pose placed by a rigid fit of the visible pelvis markers, or of all visible
markers when fewer than 3 pelvis markers are seen), and frames outside every segment are NaN.

Derivatives: within each segment the IK angles are smoothed by a zero-lag Butterworth filter
(2nd order run forward and backward = 4th order effective, the usual biomechanics convention,
Winter 2009) at `smooth_hz`, then differentiated by central differences. Generalized velocities
v follow from q̇ through Drake's kinematic map (`MapQDotToVelocity`; q̇ ≠ v for the RPY pelvis),
and v̇ by differentiating v.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.solvers import ClarabelSolver, MathematicalProgram
from scipy.signal import butter, filtfilt

from gaitdrake.body.skeleton import MARKERS, PELVIS_MARKERS, MarkerKinematics, load, subject_of
from gaitdrake.errors import DataError

_DAMPING = 1e-6  # Levenberg term (m²/rad²): keeps marker-unobservable directions still
_TRUST = 0.25  # largest Gauss-Newton step per coordinate (rad or m)
# A frame whose squared marker error fell by less than this fraction over the last iteration has
# converged too: on directions the markers barely see, the QP solver's own accuracy (~1e-8) keeps
# the step from ever falling below the step tolerance.
STATIONARY_RTOL = 1e-9
MIN_PELVIS_MARKERS = 3  # a rigid pelvis pose needs 3 non-collinear points
MIN_VISIBLE_MARKERS = 8  # model markers a frame needs (or all the trial has, if fewer)
MAX_GAP_S = 0.1  # shorter runs of unanalysable frames are bridged, longer ones split the trial
MIN_SEGMENT_S = 0.1  # shorter analysable runs are left out (too short to filter and differentiate)


@dataclass(frozen=True)
class IKResult:
    """Inverse kinematics of a marker trajectory of T frames.

    q [T, 21]: smoothed generalized positions (rad, m) used for derivatives and dynamics
    q_raw [T, 21]: per-frame IK solutions before smoothing
    qdot, qddot [T, 21]: time derivatives of q (rad/s, m/s; rad/s², m/s²)
    v, vdot [T, 21]: generalized velocities (pelvis: world angular velocity, linear velocity)
        and their time derivatives
    All of the above are NaN on frames outside `segments`.
    marker_rmse_m: RMS marker error over all visible markers of the analysed frames (m), of q_raw
    per_frame_rmse_m [T]: per-frame RMS marker error (m); NaN where not analysed or no marker seen
    converged [T] bool: Gauss-Newton step fell below tolerance (False where not analysed)
    rate_hz: frame rate (Hz); marker_names: the data markers used, in data order
    segments: analysed frame ranges (start, stop), stop exclusive, in time order
    """

    q: np.ndarray
    q_raw: np.ndarray
    qdot: np.ndarray
    qddot: np.ndarray
    v: np.ndarray
    vdot: np.ndarray
    marker_rmse_m: float
    per_frame_rmse_m: np.ndarray
    converged: np.ndarray
    rate_hz: float
    marker_names: tuple[str, ...] = ()
    segments: tuple[tuple[int, int], ...] = ()

    @property
    def times(self) -> np.ndarray:
        """[T] frame times (s)."""
        return np.arange(self.q.shape[0]) / self.rate_hz

    @property
    def analysed(self) -> np.ndarray:
        """[T] bool: the frame lies in one of `segments`."""
        out = np.zeros(self.q.shape[0], dtype=bool)
        for a, b in self.segments:
            out[a:b] = True
        return out


class FrameIK:
    """Reusable one-frame IK solver on `skeleton` (one Drake program, reused; not thread-safe).

    tolerance: largest Gauss-Newton step (rad or m) taken as converged; a frame also counts as
    converged when its cost is stationary (`STATIONARY_RTOL`) after the last iteration.
    """

    def __init__(self, skeleton, *, max_iterations: int = 30, tolerance: float = 1e-8):
        self.skeleton = skeleton
        self.kin = MarkerKinematics(skeleton)
        self.max_iterations = max_iterations
        self.tolerance = tolerance
        nq = skeleton.layout.nq
        self.lower, self.upper = skeleton.q_limits()
        self.prog = MathematicalProgram()
        self.dq = self.prog.NewContinuousVariables(nq, "dq")
        self.cost = self.prog.AddQuadraticCost(np.eye(nq), np.zeros(nq), self.dq)
        self.box = self.prog.AddBoundingBoxConstraint(-np.ones(nq), np.ones(nq), self.dq)
        self.solver = ClarabelSolver()

    def solve(self, q0: np.ndarray, target: np.ndarray, weight: np.ndarray,
              max_iterations: int | None = None) -> tuple[np.ndarray, float, bool]:
        """Fit one frame.

        q0 [21] start; target [K, 3] marker positions (m) of the K model markers (NaN rows
        skipped); weight [K] ≥ 0. Returns (q [21], rmse over visible markers (m), converged).
        """
        seen = np.isfinite(target).all(axis=1) & (weight > 0)
        if not seen.any():
            return q0.copy(), float("nan"), False
        w = np.repeat(np.sqrt(weight[seen]), 3)
        q = np.clip(q0, self.lower, self.upper)
        converged = False
        cost_before = np.inf  # Σ w err² before the last step
        for _ in range(max_iterations or self.max_iterations):
            p, J = self.kin.positions_and_jacobian(q)
            r = w * (p[seen] - target[seen]).ravel()
            cost_before = float(r @ r)
            A = w[:, None] * J[seen].reshape(-1, J.shape[-1])
            H = A.T @ A + _DAMPING * np.eye(len(q))
            # Clarabel minimises ½ xᵀQx + bᵀx, so Q = 2H, b = 2Aᵀr
            self.cost.evaluator().UpdateCoefficients(2.0 * H, 2.0 * A.T @ r)
            lo = np.maximum(self.lower - q, -_TRUST)
            hi = np.minimum(self.upper - q, _TRUST)
            self.box.evaluator().UpdateLowerBound(lo)
            self.box.evaluator().UpdateUpperBound(hi)
            result = self.solver.Solve(self.prog)
            if not result.is_success():
                break
            step = result.GetSolution(self.dq)
            q = np.clip(q + step, self.lower, self.upper)
            if np.max(np.abs(step)) < self.tolerance:
                converged = True
                break
        p = self.kin.positions(q)
        err = np.linalg.norm(p[seen] - target[seen], axis=1)
        w_seen = weight[seen]
        cost = float(np.sum(w_seen * err**2))
        converged = converged or cost_before - cost <= STATIONARY_RTOL * cost
        return q, float(np.sqrt(cost / np.sum(w_seen))), converged


def _kabsch(p_PM: np.ndarray, p_WM: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid fit p_WM ≈ R p_PM + t. p_PM, p_WM [K, 3] (K ≥ 3) -> (R_WP [3, 3], p_WP [3])."""
    a, b = p_PM.mean(axis=0), p_WM.mean(axis=0)
    U, _, Vt = np.linalg.svd((p_PM - a).T @ (p_WM - b))
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return R, b - R @ a


def initial_pose(skeleton, target: np.ndarray) -> np.ndarray:
    """q [21]: standing pose with the pelvis placed by a rigid fit to this frame's markers.

    target [20, 3]: marker positions (m) in `MARKERS` order, NaN where unseen. The fit uses the
    visible pelvis markers (ASIS/PSIS) when there are at least 3, else every visible marker of the
    standing pose (the rest of the body then starts upright). Raises DataError with fewer than 3
    visible markers.
    """
    L = skeleton.layout
    plant = skeleton.plant
    q = skeleton.standing_q()
    seen = np.isfinite(target).all(axis=1)
    pelvis = [MARKERS.index(m) for m in PELVIS_MARKERS if seen[MARKERS.index(m)]]
    idx = pelvis if len(pelvis) >= MIN_PELVIS_MARKERS else list(np.flatnonzero(seen))
    if len(idx) < 3:
        raise DataError(f"IK start: need at least 3 visible markers to place the pelvis, "
                        f"found {len(idx)}")
    ctx = plant.CreateDefaultContext()
    plant.SetPositions(ctx, q)
    X_WP = plant.EvalBodyPoseInWorld(ctx, plant.GetBodyByName("pelvis"))
    p_WM_model = MarkerKinematics(skeleton).positions(q)
    p_PM = np.stack([X_WP.inverse().multiply(p_WM_model[i]) for i in idx])
    R, t = _kabsch(p_PM, target[idx])
    X = RigidTransform(RotationMatrix(R), t)
    q[L.base_rpy_q] = RollPitchYaw(X.rotation()).vector()
    q[L.base_xyz_q] = X.translation()
    return q


def marker_needs(target: np.ndarray, weight: np.ndarray) -> tuple[int, int]:
    """(pelvis markers, model markers) a frame needs visible to be analysable: the trial's own
    count where it has fewer than MIN_PELVIS_MARKERS / MIN_VISIBLE_MARKERS, and never fewer than
    3 markers in all (a rigid start needs 3 points).

    target [T, 20, 3] model-order marker positions (NaN = unseen), weight [20].
    """
    seen = np.isfinite(target).all(axis=2) & (weight > 0)
    pelvis = [MARKERS.index(m) for m in PELVIS_MARKERS]
    need_pelvis = min(MIN_PELVIS_MARKERS, int(seen[:, pelvis].any(axis=0).sum()))
    need_all = max(3, min(MIN_VISIBLE_MARKERS, int(seen.any(axis=0).sum())))
    return need_pelvis, need_all


def analysable_frames(target: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """[T] bool: frames with the visible markers of `marker_needs`, enough to start or continue IK.

    target [T, 20, 3] model-order marker positions (NaN = unseen), weight [20].
    """
    seen = np.isfinite(target).all(axis=2) & (weight > 0)
    pelvis = [MARKERS.index(m) for m in PELVIS_MARKERS]
    need_pelvis, need_all = marker_needs(target, weight)
    return (seen[:, pelvis].sum(axis=1) >= need_pelvis) & (seen.sum(axis=1) >= need_all)


def find_segments(ok: np.ndarray, rate_hz: float, max_gap_s: float = MAX_GAP_S,
                  min_segment_s: float = MIN_SEGMENT_S) -> tuple[tuple[int, int], ...]:
    """Analysed segments (start, stop) of the frames marked ok [T]: runs of ok frames joined across
    gaps of at most max_gap_s, each starting and ending on an ok frame, kept when they last at
    least min_segment_s and 3 frames (a trial shorter than that may be one segment)."""
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return ()
    max_gap = int(np.floor(max_gap_s * rate_hz + 1e-9))
    breaks = np.flatnonzero(np.diff(idx) - 1 > max_gap)
    starts = np.concatenate([[idx[0]], idx[breaks + 1]])
    stops = np.concatenate([idx[breaks], [idx[-1]]]) + 1
    min_len = min(max(3, int(np.ceil(min_segment_s * rate_hz - 1e-9))), len(ok))
    return tuple((int(a), int(b)) for a, b in zip(starts, stops) if b - a >= min_len)


def _lowpass(x: np.ndarray, rate_hz: float, cutoff_hz: float | None) -> np.ndarray:
    """Zero-lag Butterworth (2nd order, forward-backward) along axis 0 of x [T, ...]."""
    if cutoff_hz is None or x.shape[0] < 4 or cutoff_hz >= 0.5 * rate_hz:
        return x.copy()
    b, a = butter(2, cutoff_hz / (0.5 * rate_hz))
    # pad by about one cutoff period: the default 9 samples leave edge transients in q̈
    pad = max(3 * max(len(a), len(b)), int(rate_hz / cutoff_hz))
    return filtfilt(b, a, x, axis=0, padlen=min(pad, x.shape[0] - 1))


def differentiate(q: np.ndarray, rate_hz: float, skeleton) -> tuple[np.ndarray, ...]:
    """q [T, 21] (already smooth) -> (q̇, q̈, v, v̇), each [T, 21], by central differences.

    v = N⁺(q) q̇ through `plant.MapQDotToVelocity` (the RPY pelvis's angular velocity in world).
    """
    plant = skeleton.plant
    ctx = plant.CreateDefaultContext()
    dt = 1.0 / rate_hz
    edge = 2 if q.shape[0] >= 3 else 1
    qdot = np.gradient(q, dt, axis=0, edge_order=edge) if q.shape[0] > 1 else np.zeros_like(q)
    qddot = np.gradient(qdot, dt, axis=0, edge_order=edge) if q.shape[0] > 1 else np.zeros_like(q)
    v = np.empty_like(qdot)
    for k in range(q.shape[0]):
        plant.SetPositions(ctx, q[k])
        v[k] = plant.MapQDotToVelocity(ctx, qdot[k])
    vdot = np.gradient(v, dt, axis=0, edge_order=edge) if q.shape[0] > 1 else np.zeros_like(v)
    return qdot, qddot, v, vdot


def _model_targets(p_WM, mask, marker_names, weights) -> tuple[np.ndarray, np.ndarray, list]:
    """Check the inputs; -> (targets [T, 20, 3] in MARKERS order, NaN where the data lacks or
    masks a marker; weights [20]; the data's marker names that are model markers)."""
    if p_WM.ndim != 3 or p_WM.shape[2] != 3 or mask.shape != p_WM.shape[:2]:
        raise DataError(f"IK: p_WM must be [T, M, 3] with mask [T, M]; got {p_WM.shape} "
                        f"and {mask.shape}")
    if len(marker_names) != p_WM.shape[1]:
        raise DataError(f"IK: {len(marker_names)} marker names for {p_WM.shape[1]} markers")
    if p_WM.shape[0] == 0:
        raise DataError("IK: the trial has no frames")
    weights = weights or {}
    unknown = [n for n in weights if n not in MARKERS]
    if unknown:
        raise DataError(f"IK: weights name unknown marker(s) {unknown}")
    target = np.full((p_WM.shape[0], len(MARKERS), 3), np.nan)
    used = []
    for j, name in enumerate(marker_names):
        if name in MARKERS:
            target[:, MARKERS.index(name)] = np.where(mask[:, j, None], p_WM[:, j], np.nan)
            used.append(name)
    if not used:
        raise DataError(f"IK: none of the data's markers {tuple(marker_names)} is a model marker "
                        f"{MARKERS}")
    return target, np.array([weights.get(n, 1.0) for n in MARKERS]), used


def _solve_segment(solver: FrameIK, target, w, q_start, first_iterations):
    """Per-frame IK over target [S, 20, 3] from q_start [21] -> (q_raw [S, 21], rmse [S],
    converged [S], Σ w·err², Σ w over the visible markers)."""
    S = target.shape[0]
    q_raw = np.empty((S, len(q_start)))
    rmse = np.full(S, np.nan)
    converged = np.zeros(S, dtype=bool)
    sq_sum = n_sum = 0.0
    q_prev = q_start
    for k in range(S):
        q_prev, rmse[k], converged[k] = solver.solve(
            q_prev, target[k], w, max_iterations=first_iterations if k == 0 else None)
        q_raw[k] = q_prev
        if np.isfinite(rmse[k]):
            n_seen = float(np.sum(w[np.isfinite(target[k]).all(axis=1)]))
            sq_sum += rmse[k] ** 2 * n_seen
            n_sum += n_seen
    return q_raw, rmse, converged, sq_sum, n_sum


def solve_ik(p_WM: np.ndarray, mask: np.ndarray, rate_hz: float, skeleton, *,
             marker_names=MARKERS, weights: dict[str, float] | None = None,
             smooth_hz: float | None = 6.0, q0: np.ndarray | None = None,
             first_frame_iterations: int = 100, max_gap_s: float = MAX_GAP_S) -> IKResult:
    """Inverse kinematics of a whole trial, segment by segment (see the module docstring).

    p_WM [T, M, 3] marker positions (m), mask [T, M] bool (False = not measured), rate_hz (Hz),
    skeleton: a `gaitdrake.body.skeleton.Skeleton`; marker_names [M]: names of the data's markers
    (those not in the model are ignored); weights: per marker name (default 1); smooth_hz:
    Butterworth cutoff (Hz) for the derivatives (None = no smoothing); q0 [21]: start of the first
    segment (default: standing pose placed on the visible markers); max_gap_s: longest run of
    unanalysable frames bridged inside a segment.
    Raises DataError on inconsistent shapes, when no model marker is present, or when no segment
    has enough visible markers.
    """
    p_WM = np.asarray(p_WM, dtype=float)
    mask = np.asarray(mask, dtype=bool)
    if not rate_hz > 0:
        raise DataError(f"IK: rate {rate_hz} Hz is not positive")
    L = skeleton.layout
    target, w, used = _model_targets(p_WM, mask, marker_names, weights)
    if q0 is not None and np.shape(q0) != (L.nq,):
        raise DataError(f"IK: q0 must have shape ({L.nq},), got {np.shape(q0)}")
    segments = find_segments(analysable_frames(target, w), rate_hz, max_gap_s)
    if not segments:
        need_pelvis, need_all = marker_needs(target, w)
        raise DataError(f"IK: no run of at least {MIN_SEGMENT_S} s (3 frames) with {need_pelvis} of "
                        f"the pelvis markers {' '.join(PELVIS_MARKERS)} and {need_all} model "
                        f"markers visible (the trial has {' '.join(used)})")
    T = p_WM.shape[0]
    out = {k: np.full((T, L.nq), np.nan) for k in ("q_raw", "q", "qdot", "qddot", "v", "vdot")}
    rmse = np.full(T, np.nan)
    converged = np.zeros(T, dtype=bool)
    solver = FrameIK(skeleton)
    sq_sum = n_sum = 0.0
    for i, (a, b) in enumerate(segments):
        start = (np.asarray(q0, dtype=float).copy() if q0 is not None and i == 0
                 else initial_pose(skeleton, target[a]))
        q_raw, rmse[a:b], converged[a:b], sq, n = _solve_segment(
            solver, target[a:b], w, start, first_frame_iterations)
        sq_sum, n_sum = sq_sum + sq, n_sum + n
        q_cont = q_raw.copy()
        q_cont[:, L.base_rpy_q] = np.unwrap(q_raw[:, L.base_rpy_q], axis=0)
        q = _lowpass(q_cont, rate_hz, smooth_hz)
        for key, val in zip(("q_raw", "q", "qdot", "qddot", "v", "vdot"),
                            (q_raw, q) + differentiate(q, rate_hz, skeleton)):
            out[key][a:b] = val
    if n_sum == 0:
        raise DataError("IK: no marker is visible in any analysed frame")
    return IKResult(**out, marker_rmse_m=float(np.sqrt(sq_sum / n_sum)), per_frame_rmse_m=rmse,
                    converged=converged, rate_hz=float(rate_hz), marker_names=tuple(used),
                    segments=segments)


def trial_ik(trial, skeleton=None, **kwargs) -> IKResult:
    """IK of a `gaitdrake.io.records.Trial` on `skeleton` (default: scaled to the trial's subject,
    the reference 1.75 m / 75 kg when unknown). kwargs go to `solve_ik`."""
    if skeleton is None:
        skeleton = load(subject_of(trial))
    return solve_ik(trial.p_WM, trial.mask, trial.rate_hz, skeleton,
                    marker_names=trial.marker_names, **kwargs)

"""Inverse kinematics: marker trajectories -> joint trajectories q(t), q̇, q̈ on the skeleton.

Per frame, weighted marker least squares within the joint limits,
    min_q  Σ_m w_m ‖p_WM(q) − p̂_WM‖²   s.t.  joint_lower ≤ q_joint ≤ joint_upper,
solved by Gauss-Newton: each step is a box-constrained QP in Δq (the analytic marker Jacobian of
`MarkerKinematics`, a small Levenberg damping, a trust box) solved through Drake
MathematicalProgram with Clarabel. The program is built once and its coefficients updated, so a
step costs a fraction of a millisecond. Each frame is warm-started from the previous solution; the
first frame from the standing pose with the pelvis placed by a rigid (Kabsch) fit of the
ASIS/PSIS markers. Masked (NaN) markers are skipped frame by frame.

Derivatives: the IK angles are smoothed by a zero-lag Butterworth filter (2nd order run forward
and backward = 4th order effective, the usual biomechanics convention, Winter 2009) at
`smooth_hz`, then differentiated by central differences. Generalized velocities v follow from q̇
through Drake's kinematic map (`MapQDotToVelocity`; q̇ ≠ v for the RPY pelvis), and v̇ by
differentiating v.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gaitdrake.errors import DataError
from gaitdrake.body.skeleton import MARKERS, PELVIS_MARKERS, MarkerKinematics

_DAMPING = 1e-6  # Levenberg term (m²/rad²): keeps marker-unobservable directions still
_TRUST = 0.25  # largest Gauss-Newton step per coordinate (rad or m)


@dataclass(frozen=True)
class IKResult:
    """Inverse kinematics of a marker trajectory of T frames.

    q [T, 21]: smoothed generalized positions (rad, m) used for derivatives and dynamics
    q_raw [T, 21]: per-frame IK solutions before smoothing
    qdot, qddot [T, 21]: time derivatives of q (rad/s, m/s; rad/s², m/s²)
    v, vdot [T, 21]: generalized velocities (pelvis: world angular velocity, linear velocity)
        and their time derivatives
    marker_rmse_m: RMS marker error over all visible markers and frames (m), of q_raw
    per_frame_rmse_m [T]: per-frame RMS marker error (m); NaN where no marker was visible
    converged [T] bool: Gauss-Newton step fell below tolerance
    rate_hz: frame rate (Hz); marker_names: the data markers used, in data order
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

    @property
    def times(self) -> np.ndarray:
        """[T] frame times (s)."""
        return np.arange(self.q.shape[0]) / self.rate_hz


class FrameIK:
    """Reusable one-frame IK solver on `skeleton` (one Drake program, reused; not thread-safe).

    tolerance: largest Gauss-Newton step (rad or m) taken as converged.
    """

    def __init__(self, skeleton, *, max_iterations: int = 30, tolerance: float = 1e-8):
        from pydrake.solvers import ClarabelSolver, MathematicalProgram

        self.skeleton = skeleton
        self.kin = MarkerKinematics(skeleton)
        self.max_iterations = max_iterations
        self.tolerance = tolerance
        L = skeleton.layout
        nq = L.nq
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
        for _ in range(max_iterations or self.max_iterations):
            p, J = self.kin.positions_and_jacobian(q)
            r = w * (p[seen] - target[seen]).ravel()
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
        rmse = float(np.sqrt(np.sum(w_seen * err**2) / np.sum(w_seen)))
        return q, rmse, converged


def _kabsch(p_PM: np.ndarray, p_WM: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rigid fit p_WM ≈ R p_PM + t. p_PM, p_WM [K, 3] (K ≥ 3) -> (R_WP [3, 3], p_WP [3])."""
    a, b = p_PM.mean(axis=0), p_WM.mean(axis=0)
    U, _, Vt = np.linalg.svd((p_PM - a).T @ (p_WM - b))
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return R, b - R @ a


def initial_pose(skeleton, target: np.ndarray) -> np.ndarray:
    """q [21]: standing pose with the pelvis placed by the ASIS/PSIS markers.

    target [20, 3]: marker positions (m) in `MARKERS` order, NaN where unseen. Needs ≥ 3 of the
    four pelvis markers in this frame.
    """
    from pydrake.math import RollPitchYaw, RigidTransform, RotationMatrix

    L = skeleton.layout
    plant = skeleton.plant
    q = skeleton.standing_q()
    idx = [MARKERS.index(m) for m in PELVIS_MARKERS]
    seen = [i for i in idx if np.isfinite(target[i]).all()]
    if len(seen) < 3:
        raise DataError(f"IK start: need at least 3 of the pelvis markers {PELVIS_MARKERS} in the "
                        f"first frame, found {len(seen)}")
    ctx = plant.CreateDefaultContext()
    plant.SetPositions(ctx, q)
    X_WP = plant.EvalBodyPoseInWorld(ctx, plant.GetBodyByName("pelvis"))
    p_WM_model = MarkerKinematics(skeleton).positions(q)
    p_PM = np.stack([X_WP.inverse().multiply(p_WM_model[i]) for i in seen])
    R, t = _kabsch(p_PM, target[seen])
    X = RigidTransform(RotationMatrix(R), t)
    q[L.base_rpy_q] = RollPitchYaw(X.rotation()).vector()
    q[L.base_xyz_q] = X.translation()
    return q


def _lowpass(x: np.ndarray, rate_hz: float, cutoff_hz: float | None) -> np.ndarray:
    """Zero-lag Butterworth (2nd order, forward-backward) along axis 0 of x [T, ...]."""
    from scipy.signal import butter, filtfilt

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


def solve_ik(p_WM: np.ndarray, mask: np.ndarray, rate_hz: float, skeleton, *,
             marker_names=MARKERS, weights: dict[str, float] | None = None,
             smooth_hz: float | None = 6.0, q0: np.ndarray | None = None,
             first_frame_iterations: int = 100) -> IKResult:
    """Inverse kinematics of a whole trial.

    p_WM [T, M, 3] marker positions (m), mask [T, M] bool (False = not measured), rate_hz (Hz),
    skeleton: a `gaitdrake.body.skeleton.Skeleton`; marker_names [M]: names of the data's markers
    (those not in the model are ignored); weights: per marker name (default 1); smooth_hz:
    Butterworth cutoff (Hz) for the derivatives (None = no smoothing); q0 [21]: start of the first
    frame (default: standing pose placed on the pelvis markers).
    Raises DataError on inconsistent shapes or when no model marker is present.
    """
    p_WM = np.asarray(p_WM, dtype=float)
    mask = np.asarray(mask, dtype=bool)
    if p_WM.ndim != 3 or p_WM.shape[2] != 3 or mask.shape != p_WM.shape[:2]:
        raise DataError(f"IK: p_WM must be [T, M, 3] with mask [T, M]; got {p_WM.shape} "
                        f"and {mask.shape}")
    if len(marker_names) != p_WM.shape[1]:
        raise DataError(f"IK: {len(marker_names)} marker names for {p_WM.shape[1]} markers")
    if not rate_hz > 0:
        raise DataError(f"IK: rate {rate_hz} Hz is not positive")
    T = p_WM.shape[0]
    if T == 0:
        raise DataError("IK: the trial has no frames")
    weights = weights or {}
    unknown = [n for n in weights if n not in MARKERS]
    if unknown:
        raise DataError(f"IK: weights name unknown marker(s) {unknown}")
    # model-order targets: [T, 20, 3], NaN where the data lacks or masks a marker
    target = np.full((T, len(MARKERS), 3), np.nan)
    used = []
    for j, name in enumerate(marker_names):
        if name in MARKERS:
            i = MARKERS.index(name)
            target[:, i] = np.where(mask[:, j, None], p_WM[:, j], np.nan)
            used.append(name)
    if not used:
        raise DataError(f"IK: none of the data's markers {tuple(marker_names)} is a model marker "
                        f"{MARKERS}")
    w = np.array([weights.get(n, 1.0) for n in MARKERS])
    solver = FrameIK(skeleton)
    q_prev = np.asarray(q0, dtype=float).copy() if q0 is not None else initial_pose(skeleton, target[0])
    if q_prev.shape != (skeleton.layout.nq,):
        raise DataError(f"IK: q0 must have shape ({skeleton.layout.nq},), got {q_prev.shape}")
    q_raw = np.empty((T, skeleton.layout.nq))
    rmse = np.full(T, np.nan)
    converged = np.zeros(T, dtype=bool)
    sq_sum, n_sum = 0.0, 0.0
    for k in range(T):
        q_prev, rmse[k], converged[k] = solver.solve(
            q_prev, target[k], w, max_iterations=first_frame_iterations if k == 0 else None)
        q_raw[k] = q_prev
        n_seen = float(np.sum(w[np.isfinite(target[k]).all(axis=1)]))
        if np.isfinite(rmse[k]):
            sq_sum += rmse[k] ** 2 * n_seen
            n_sum += n_seen
    if n_sum == 0:
        raise DataError("IK: no marker is visible in any frame")
    L = skeleton.layout
    q_cont = q_raw.copy()
    q_cont[:, L.base_rpy_q] = np.unwrap(q_raw[:, L.base_rpy_q], axis=0)
    q = _lowpass(q_cont, rate_hz, smooth_hz)
    qdot, qddot, v, vdot = differentiate(q, rate_hz, skeleton)
    return IKResult(q=q, q_raw=q_raw, qdot=qdot, qddot=qddot, v=v, vdot=vdot,
                    marker_rmse_m=float(np.sqrt(sq_sum / n_sum)), per_frame_rmse_m=rmse,
                    converged=converged, rate_hz=float(rate_hz), marker_names=tuple(used))


def trial_ik(trial, skeleton=None, **kwargs) -> IKResult:
    """IK of a `gaitdrake.io.records.Trial` on `skeleton` (default: scaled to the trial's subject,
    the reference 1.75 m / 75 kg when unknown). kwargs go to `solve_ik`."""
    from gaitdrake.body.skeleton import load, subject_of

    if skeleton is None:
        skeleton = load(subject_of(trial))
    return solve_ik(trial.p_WM, trial.mask, trial.rate_hz, skeleton,
                    marker_names=trial.marker_names, **kwargs)

"""Subject calibration: per-segment scales and per-marker offsets fitted to a static trial
(optionally refined over frames of a walking trial), the body shared by every frame.

Unknowns: θ = [s (9, `segments.SCALE_NAMES`), d (20 × 3 marker offsets, m, body frame),
q_f (21 per frame)]. Cost (bounded nonlinear least squares)
    (1/F) Σ_f Σ_m ‖p_m(q_f; s, d) − p̂_fm‖²  +  (w_floor/F) Σ_{f standing} Σ_c z_c(q_f; s)²
      +  λ_d Σ_m ‖d_m‖²  +  λ_s Σ_k (s_k − 1)²
s.t.  SCALE_BOUNDS on s, |d| ≤ MAX_OFFSET_M, joint limits on q, where z_c is the height of the
lowest point of foot contact sphere c (8 spheres): the static frames stand on both feet, so the
scaled feet are put on the floor (z = 0). The offsets are regularised toward
the protocol's nominal placement (d = 0) and the scales toward the height-scaled model (s = 1).
Solved by Levenberg-Marquardt: each step a box-constrained QP in Δθ through Drake's
MathematicalProgram (Clarabel). The marker model is a vectorised forward kinematics of the
skeleton's tree read from the height-scaled plant (identical to the plant `segments.apply` builds;
tests/test_calibrate.py checks it); ∂p/∂q and ∂p/∂s by central differences, ∂p/∂d exactly.

The hip joint centres stay at the model's Bell placement (fractions of the inter-ASIS width,
moving with pelvis_width / pelvis_height). A segment without child joints (foot, trunk) has its
scale and its markers' offsets told apart only by the regulariser.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from pydrake.solvers import ClarabelSolver, MathematicalProgram

from gaitdrake.body import segments
from gaitdrake.body.ik import FrameIK, analysable_frames, initial_pose
from gaitdrake.body.skeleton import JOINTS, MARKERS, Subject, load, subject_of
from gaitdrake.errors import DataError

NS, NM = len(segments.SCALE_NAMES), len(MARKERS)
_FD_STEP = 1e-6  # central-difference step (rad, m, scale)
_TRUST = np.array([0.05, 0.02, 0.2])  # largest step of a scale, an offset (m), a coordinate


class TreeModel:
    """Marker positions of the skeleton as a function of (q, scales, offsets), vectorised over
    frames. Built from the height-scaled plant of `subject` (no segment scales of its own)."""

    def __init__(self, subject: Subject):
        sk = load(Subject(subject.height_m, subject.mass_kg))
        plant = sk.plant
        self.layout = sk.layout
        self.q_lower, self.q_upper = sk.q_limits()
        self.joints = []  # (parent, child, c_PC [3], axis [3], q index)
        for name in JOINTS:
            j = plant.GetJointByName(name)
            X = j.frame_on_parent().GetFixedPoseInBodyFrame()
            if not np.allclose(X.rotation().matrix(), np.eye(3)):
                raise ValueError(f"joint {name}: calibration needs parallel body frames at q = 0")
            self.joints.append((j.parent_body().name(), j.child_body().name(), X.translation(),
                                np.asarray(j.revolute_axis(), float), j.position_start()))
        self.marker_body = [f.body().name() for f in sk.marker_frames]
        self.marker_nominal = np.stack([f.GetFixedPoseInBodyFrame().translation()
                                        for f in sk.marker_frames])
        self.spheres = [(plant.get_body(f.body_index).name(), f.p_BS, f.radius)
                        for f in sk.foot_spheres]

    def body_poses(self, q: np.ndarray, scales: np.ndarray):
        """q [F, 21], scales [9] -> ({body: R_WB [F, 3, 3]}, {body: p_WB [F, 3]})."""
        s = dict(zip(segments.SCALE_NAMES, scales))
        L = self.layout
        R = {"pelvis": _rpy_matrix(q[:, L.base_rpy_q])}
        o = {"pelvis": q[:, L.base_xyz_q]}
        for parent, child, c, axis, iq in self.joints:
            R[child] = R[parent] @ _axis_rotation(axis, q[:, iq])
            o[child] = o[parent] + R[parent] @ (segments.axis_scales(parent, s) * c)
        return R, o

    def markers(self, q: np.ndarray, scales: np.ndarray, offsets: np.ndarray):
        """q [F, 21], scales [9], offsets [20, 3] -> (p_WM [F, 20, 3], R_WB of each marker's
        body [F, 20, 3, 3])."""
        R, o = self.body_poses(q, scales)
        s = dict(zip(segments.SCALE_NAMES, scales))
        p = np.empty((q.shape[0], NM, 3))
        Rm = np.empty((q.shape[0], NM, 3, 3))
        for m, body in enumerate(self.marker_body):
            local = segments.axis_scales(body, s) * self.marker_nominal[m] + offsets[m]
            p[:, m] = o[body] + R[body] @ local
            Rm[:, m] = R[body]
        return p, Rm

    def points(self, q: np.ndarray, scales: np.ndarray, offsets: np.ndarray):
        """As `markers`, with the lowest points of the 8 foot contact spheres (centre minus
        radius along world z) appended: (p [F, 28, 3], R_WB of the 20 markers [F, 20, 3, 3])."""
        p, Rm = self.markers(q, scales, offsets)
        R, o = self.body_poses(q, scales)
        s = dict(zip(segments.SCALE_NAMES, scales))
        low = np.empty((q.shape[0], len(self.spheres), 3))
        for i, (body, p_BS, radius) in enumerate(self.spheres):
            k = segments.axis_scales(body, s)
            low[:, i] = o[body] + R[body] @ (k * p_BS)
            low[:, i, 2] -= radius * float(np.cbrt(np.prod(k)))
        return np.concatenate([p, low], axis=1), Rm


def _rpy_matrix(rpy: np.ndarray) -> np.ndarray:
    """[F, 3] roll, pitch, yaw -> [F, 3, 3] Rz(yaw) Ry(pitch) Rx(roll) (Drake's RollPitchYaw)."""
    cr, sr = np.cos(rpy[:, 0]), np.sin(rpy[:, 0])
    cp, sp = np.cos(rpy[:, 1]), np.sin(rpy[:, 1])
    cy, sy = np.cos(rpy[:, 2]), np.sin(rpy[:, 2])
    return np.stack([
        np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
        np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
        np.stack([-sp, cp * sr, cp * cr], -1)], -2)


def _axis_rotation(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Unit axis [3], angles [F] -> [F, 3, 3] rotations (Rodrigues)."""
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    c, s = np.cos(angle)[:, None, None], np.sin(angle)[:, None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


@dataclass
class Calibration:
    """A fitted body. scales {SCALE_NAMES: factor}, offsets {marker: [3] m, body frame},
    height_m, mass_kg, protocol (marker set label), rmse_m: marker RMSE over the fitted frames,
    seconds: solve time, frames: (static, walking) frames used, iterations, walk_frames_used:
    the walking trial's frame indices fitted (to score IK on the others), floor_rms_m: RMS
    height of the foot spheres' lowest points over the standing frames (m)."""

    scales: dict[str, float]
    offsets: dict[str, np.ndarray]
    height_m: float
    mass_kg: float
    protocol: str = ""
    rmse_m: float = float("nan")
    seconds: float = 0.0
    frames: tuple[int, int] = (0, 0)
    iterations: int = 0
    sources: tuple[str, ...] = field(default_factory=tuple)
    walk_frames_used: tuple[int, ...] = ()
    floor_rms_m: float = float("nan")

    @property
    def subject(self) -> Subject:
        """The calibrated Subject (skeleton.load(calibration.subject) builds its plant)."""
        return Subject(self.height_m, self.mass_kg,
                       segment_scales=tuple((k, float(v)) for k, v in self.scales.items()),
                       marker_offsets=tuple((m, *map(float, d)) for m, d in self.offsets.items()))


def protocol_of(trial) -> str:
    """The marker protocol the reader recognised (its "marker protocol: ..." note), or ""."""
    for note in trial.notes:
        if note.startswith("marker protocol: "):
            return note[len("marker protocol: "):].split(" (")[0]
    return ""


def model_targets(trial) -> np.ndarray:
    """Trial -> [T, 20, 3] marker positions in MARKERS order, NaN where absent or masked."""
    target = np.full((trial.p_WM.shape[0], NM, 3), np.nan)
    for j, name in enumerate(trial.marker_names):
        if name in MARKERS:
            target[:, MARKERS.index(name)] = np.where(trial.mask[:, j, None], trial.p_WM[:, j],
                                                      np.nan)
    return target


def pick_frames(target: np.ndarray, count: int) -> np.ndarray:
    """Up to `count` frame indices evenly spread over the frames showing the most markers."""
    seen = np.isfinite(target).all(axis=2).sum(axis=1)
    ok = np.flatnonzero((seen == seen.max()) & analysable_frames(target, np.ones(NM)))
    if ok.size == 0:
        raise DataError("calibrate: no frame has enough visible markers")
    return ok[np.unique(np.linspace(0, ok.size - 1, min(count, ok.size)).round().astype(int))]


def initial_poses(subject: Subject, target: np.ndarray, calibrated: bool = False) -> np.ndarray:
    """[F, 21] per-frame IK of target [F, 20, 3] on the skeleton of `subject` (with calibrated,
    its segment scales and offsets; otherwise the height-scaled model)."""
    sk = load(subject if calibrated else Subject(subject.height_m, subject.mass_kg))
    solver = FrameIK(sk)
    w = np.ones(NM)
    return np.stack([solver.solve(initial_pose(sk, t), t, w, max_iterations=100)[0]
                     for t in target])


class BodyFit:
    """The bounded least-squares problem of the module docstring over target [F, 20, 3] (NaN =
    unseen), solved from q0 [F, 21], scales0 [9], offsets0 [20, 3]. on_floor [F] bool: frames
    standing on both feet, whose 8 foot spheres' lowest points are drawn to the floor (z = 0)
    with floor_weight per sphere (relative to one marker coordinate)."""

    def __init__(self, model: TreeModel, target: np.ndarray, *, offset_weight: float,
                 scale_weight: float, on_floor: np.ndarray | None = None,
                 floor_weight: float = 1.0):
        self.model, self.target = model, target
        self.on_floor = (np.zeros(target.shape[0], bool) if on_floor is None
                         else np.asarray(on_floor, bool))
        self.w_floor = np.sqrt(floor_weight)
        self.F = target.shape[0]
        self.seen = np.isfinite(target).all(axis=2)  # [F, 20]
        self.lam_d, self.lam_s = offset_weight, scale_weight
        self.nq = model.layout.nq
        self.n = NS + 3 * NM + self.F * self.nq
        lo_s, hi_s = segments.SCALE_BOUNDS
        self.lower = np.concatenate([np.full(NS, lo_s), np.full(3 * NM, -segments.MAX_OFFSET_M),
                                     np.tile(model.q_lower, self.F)])
        self.upper = np.concatenate([np.full(NS, hi_s), np.full(3 * NM, segments.MAX_OFFSET_M),
                                     np.tile(model.q_upper, self.F)])
        self.trust = np.concatenate([np.full(NS, _TRUST[0]), np.full(3 * NM, _TRUST[1]),
                                     np.full(self.F * self.nq, _TRUST[2])])
        self.prog = MathematicalProgram()
        self.dx = self.prog.NewContinuousVariables(self.n, "dx")
        self.cost = self.prog.AddQuadraticCost(np.eye(self.n), np.zeros(self.n), self.dx)
        self.box = self.prog.AddBoundingBoxConstraint(-np.ones(self.n), np.ones(self.n), self.dx)
        self.solver = ClarabelSolver()

    def split(self, x: np.ndarray):
        """θ [n] -> (scales [9], offsets [20, 3], q [F, 21])."""
        return (x[:NS], x[NS:NS + 3 * NM].reshape(NM, 3),
                x[NS + 3 * NM:].reshape(self.F, self.nq))

    def residuals(self, x: np.ndarray) -> np.ndarray:
        s, d, q = self.split(x)
        p, _ = self.model.points(q, s, d)
        r_data = ((p[:, :NM] - self.target)[self.seen] / np.sqrt(self.F)).ravel()
        r_floor = self.w_floor * p[self.on_floor, NM:, 2].ravel() / np.sqrt(self.F)
        return np.concatenate([r_data, r_floor, np.sqrt(self.lam_d) * d.ravel(),
                               np.sqrt(self.lam_s) * (s - 1.0)])

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """[rows of `residuals`, n] (central differences in s and q, exact in d)."""
        s, d, q = self.split(x)
        full = np.zeros((self.F, NM + len(self.model.spheres), 3, self.n))
        _, Rm = self.model.markers(q, s, d)
        for m in range(NM):
            full[:, m, :, NS + 3 * m:NS + 3 * m + 3] = Rm[:, m]
        for k in range(NS):
            e = np.zeros(NS)
            e[k] = _FD_STEP
            full[..., k] = (self.model.points(q, s + e, d)[0]
                            - self.model.points(q, s - e, d)[0]) / (2 * _FD_STEP)
        cols = NS + 3 * NM + np.arange(self.F) * self.nq
        for i in range(self.nq):
            dq = np.zeros_like(q)
            dq[:, i] = _FD_STEP
            dp = (self.model.points(q + dq, s, d)[0]
                  - self.model.points(q - dq, s, d)[0]) / (2 * _FD_STEP)
            full[np.arange(self.F), :, :, cols + i] = dp
        J_data = full[:, :NM][self.seen].reshape(-1, self.n) / np.sqrt(self.F)
        J_floor = (self.w_floor * full[self.on_floor, NM:, 2].reshape(-1, self.n)
                   / np.sqrt(self.F))
        J_reg = np.zeros((3 * NM + NS, self.n))
        J_reg[:3 * NM, NS:NS + 3 * NM] = np.sqrt(self.lam_d) * np.eye(3 * NM)
        J_reg[3 * NM:, :NS] = np.sqrt(self.lam_s) * np.eye(NS)
        return np.vstack([J_data, J_floor, J_reg])

    def step(self, x: np.ndarray, r: np.ndarray, J: np.ndarray, mu: float, trust: float):
        """One damped Gauss-Newton step within the bounds and the trust box; None on failure."""
        H = J.T @ J + mu * np.eye(self.n)
        self.cost.evaluator().UpdateCoefficients(2.0 * H, 2.0 * J.T @ r)
        box = trust * self.trust
        self.box.evaluator().UpdateLowerBound(np.maximum(self.lower - x, -box))
        self.box.evaluator().UpdateUpperBound(np.minimum(self.upper - x, box))
        result = self.solver.Solve(self.prog)
        return result.GetSolution(self.dx) if result.is_success() else None

    def solve(self, x: np.ndarray, max_iterations: int = 60, rtol: float = 1e-10):
        """Levenberg-Marquardt from θ = x -> (θ, iterations)."""
        x = np.clip(x, self.lower, self.upper)
        r = self.residuals(x)
        cost, mu, trust = float(r @ r), 1e-6, 1.0
        it = 0
        for it in range(1, max_iterations + 1):
            dx = self.step(x, r, self.jacobian(x), mu, trust)
            if dx is None:
                break
            x_new = np.clip(x + dx, self.lower, self.upper)
            r_new = self.residuals(x_new)
            cost_new = float(r_new @ r_new)
            if cost_new < cost:
                done = cost - cost_new <= rtol * cost or np.max(np.abs(dx)) < 1e-9
                x, r, cost = x_new, r_new, cost_new
                mu, trust = max(mu / 3.0, 1e-9), min(trust * 2.0, 1.0)
                if done:
                    break
            else:
                mu, trust = mu * 10.0, trust * 0.5
                if trust < 1e-6:
                    break
        return x, it

    def floor_rms(self, x: np.ndarray) -> float:
        """RMS height (m) of the foot spheres' lowest points over the standing frames (NaN
        without any)."""
        if not self.on_floor.any():
            return float("nan")
        s, d, q = self.split(x)
        z = self.model.points(q[self.on_floor], s, d)[0][:, NM:, 2]
        return float(np.sqrt(np.mean(z**2)))

    def rmse(self, x: np.ndarray) -> float:
        """Marker RMSE (m) over the visible markers of every frame at θ = x."""
        s, d, q = self.split(x)
        err = (self.model.markers(q, s, d)[0] - self.target)[self.seen]
        return float(np.sqrt(np.mean(np.sum(err**2, axis=1))))


def _fit(model, target, q0, s0, d0, weights, max_iterations, on_floor=None):
    fit = BodyFit(model, target, offset_weight=weights[0], scale_weight=weights[1],
                  on_floor=on_floor, floor_weight=weights[2])
    x, it = fit.solve(np.concatenate([s0, d0.ravel(), q0.ravel()]), max_iterations)
    s, d, q = fit.split(x)
    return s, d, q, (fit.rmse(x), fit.floor_rms(x)), it


def calibrate(static_trial, walk_trial=None, *, frames: int = 8, walk_frames: int = 24,
              height_m: float | None = None, mass_kg: float | None = None,
              offset_weight: float = 1e-2, scale_weight: float = 1e-4, floor: bool = True,
              floor_weight: float = 1.0, max_iterations: int = 60) -> Calibration:
    """Fit the body of `static_trial`'s subject (a Trial) over `frames` static frames, then, with
    `walk_trial`, refine body and poses together over those frames plus `walk_frames` frames of
    the walk. height_m / mass_kg override the trial's (reference values when neither knows).
    offset_weight λ_d, scale_weight λ_s: see the module docstring. floor: the static frames
    stand on both feet, so every foot sphere's lowest point is drawn to the floor z = 0 with
    floor_weight (False for a `static_trial` that is not a standing trial)."""
    t0 = time.perf_counter()
    base = subject_of(static_trial)
    base = Subject(height_m or base.height_m, mass_kg or base.mass_kg)
    model = TreeModel(base)
    weights = (offset_weight, scale_weight, floor_weight)
    target = model_targets(static_trial)
    target = target[pick_frames(target, frames)]
    on_floor = np.full(target.shape[0], floor)
    s, d, q, (rmse, floor_rms), it = _fit(model, target, initial_poses(base, target), np.ones(NS),
                             np.zeros((NM, 3)), weights, max_iterations, on_floor)
    used = np.zeros(0, dtype=int)
    if walk_trial is not None:
        walk = model_targets(walk_trial)
        used = pick_frames(walk, walk_frames)
        walk = walk[used]
        staged = Calibration(_scale_dict(s), _offset_dict(d), base.height_m, base.mass_kg)
        q_walk = initial_poses(staged.subject, walk, calibrated=True)
        s, d, q, (rmse, floor_rms), it2 = _fit(model, np.concatenate([target, walk]),
                                  np.concatenate([q, q_walk]), s, d, weights, max_iterations,
                                  np.concatenate([on_floor, np.zeros(len(used), bool)]))
        it += it2
    sources = tuple(t.source for t in (static_trial, walk_trial) if t is not None)
    return Calibration(_scale_dict(s), _offset_dict(d), base.height_m, base.mass_kg,
                       protocol=protocol_of(static_trial), rmse_m=rmse, floor_rms_m=floor_rms, seconds=time.perf_counter() - t0,
                       frames=(target.shape[0], len(used)), iterations=it, sources=sources,
                       walk_frames_used=tuple(int(i) for i in used))


def _scale_dict(s: np.ndarray) -> dict[str, float]:
    return {k: float(v) for k, v in zip(segments.SCALE_NAMES, s)}


def _offset_dict(d: np.ndarray) -> dict[str, np.ndarray]:
    return {m: d[i].copy() for i, m in enumerate(MARKERS)}

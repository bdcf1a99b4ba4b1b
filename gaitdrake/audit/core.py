"""Physics-consistency audit of a gait: how far a motion is from obeying Newton's laws on our skeleton.

Per frame, the equations of motion of the 21-DoF skeleton,
    M(q) v̇ + C(q, v) v − τ_g(q) + D v = B τ + Σ_c J_c(q)ᵀ f_c + S_fbᵀ w_res,
are split into the 6 floating-base rows (no actuator: only contact forces f_c, and what is left
is the residual wrench w_res = [moment about the pelvis origin, force], world frame) and the 15
actuated rows (the joint torques τ). D is the joint damping declared in the model.

- Marker trials: q, v, v̇ from `gaitdrake.body.ik`; the contact forces are unknown and estimated by a
  convex QP per frame (Drake MathematicalProgram, Clarabel): forces at the foot spheres whose lowest
  point is within `CONTACT_WINDOW_M` of the ground and slower than `CONTACT_SPEED_M_S`, inside
  Coulomb friction cones (Lorentz cones, μ), minimising ‖residual base wrench‖² plus a small
  force regulariser growing with sphere height (it picks the split among spheres).
- Our rollouts (SAP, time step dt): the simulator's recorded contact forces are used, and the
  residual is a check of the pipeline. The dynamics are evaluated at the point consistent with
  Drake's SAP step: M(q_k)(v_{k+1} − v_k)/dt + C(q_k, v_k) v_k − τ_g(q_k) + D v_{k+1} (bias
  explicit, joint damping implicit), with the contact force of step k acting at q_k: at this point
  a rollout's residual is zero up to the solver's tolerance, so anything larger is a pipeline bug.

Thresholds (pass/warn/fail) are in `THRESHOLDS` with their sources (DESIGN.md, "Physics-consistency
audit: accepted numbers"); where the literature gives none, the value is a gaitdrake convention and
is labelled so.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
from pydrake.multibody.tree import JacobianWrtVariable, MultibodyForces
from pydrake.solvers import ClarabelSolver, MathematicalProgram

from gaitdrake.body.ik import trial_ik
from gaitdrake.body.skeleton import GRAVITY, JOINTS, MARKERS, Subject, center_of_mass, load, subject_of
from gaitdrake.errors import DataError
from gaitdrake.io.mocap import read_trial
from gaitdrake.io.records import Rollout

CONTACT_WINDOW_M = 0.025  # spheres this close to the ground may carry force in the QP
# ... and only if slower than this horizontally: a swing foot passes within 1-2 cm of the ground
# (minimum toe clearance) at 3-5 m/s, a foot at heel strike moves at < 1 m/s
CONTACT_SPEED_M_S = 1.5
SKATE_CONTACT_M = 0.010  # a marker-trial sphere is "in contact" for skating below this height
SKATE_MAX_SPEED_M_S = 2.0  # ... and slower than this (faster near-ground passes are swing)
SKATE_SPEED_M_S = 0.10  # material-point slip speed above which a contact frame "skates"
FLOAT_TOLERANCE_M = 0.005  # PhysDiff-style: floating counts above 5 mm
SUPPORT_ACCEL_FRACTION = 0.2  # body needs support when COM a_z + g > 0.2 g
MIN_FORCE_N = 1.0  # contact forces below this are treated as no contact


@dataclass(frozen=True)
class Threshold:
    """pass if value ≤ pass_max (or inside [pass_min, pass_max]), warn up to warn_max, else fail."""

    pass_max: float
    warn_max: float
    unit: str
    source: str
    pass_min: float | None = None
    warn_min: float | None = None

    def verdict(self, value: float) -> str:
        if self.pass_min is not None and value < self.pass_min:
            return "warn" if self.warn_min is not None and value >= self.warn_min else "fail"
        if value <= self.pass_max:
            return "pass"
        return "warn" if value <= self.warn_max else "fail"


_RRA = "OpenSim RRA best practices"
_HICKS = "Hicks et al. 2015 (J Biomech Eng 137:020905)"
_OURS = "gaitdrake convention (no published threshold)"
_SCHWARTZ = ("pass within the healthy range at any speed: largest |mean ± SD| of the VeryFast band, "
             "Schwartz, Rozumalski & Trost 2008 (J Biomech 41:1639); warn up to 2x")
THRESHOLDS: dict[str, Threshold] = {
    "residual_force_peak_n": Threshold(10.0, 25.0, "N", _RRA + ": peak 10-25 N"),
    "residual_force_rms_n": Threshold(5.0, 15.0, "N", _RRA + ": RMS 5-15 N"),
    "residual_force_pct_peak_external": Threshold(5.0, 10.0, "%", _HICKS + ": < 5 % of peak external force; warn to 2x (ours)"),
    "residual_moment_peak_nm": Threshold(75.0, 150.0, "N m", _RRA + ": peak < 75 N m; warn to 2x (ours)"),
    "residual_moment_rms_nm": Threshold(50.0, 100.0, "N m", _RRA + ": RMS < 50 N m; warn to 2x (ours)"),
    "residual_moment_pct_com_height_peak_external": Threshold(1.0, 2.0, "%", _HICKS + ": < 1 % of COM height x peak external force; warn to 2x (ours)"),
    "ik_marker_rmse_cm": Threshold(2.0, 4.0, "cm", "AddBiomechanics: marker RMSE < 2 cm; OpenSim IK: max 2-4 cm"),
    "penetration_max_mm": Threshold(5.0, 10.0, "mm", _OURS),
    "floating_max_mm": Threshold(FLOAT_TOLERANCE_M * 1e3, 15.0, "mm", "PhysDiff-style floating beyond 5 mm; fail above 15 mm (ours)"),
    "foot_skate_pct_contact": Threshold(5.0, 20.0, "%", _OURS + f"; skating = slip faster than {SKATE_SPEED_M_S} m/s"),
    "friction_cone_violation": Threshold(0.01, 0.10, "", "Coulomb: ‖f_t‖ ≤ μ f_n; 1 % tolerance (ours)"),
    "ground_pull_max_n": Threshold(MIN_FORCE_N, 10.0, "N", "unilateral contact: the ground only pushes (ours)"),
    "joint_limit_violation_deg_s": Threshold(1.0, 5.0, "deg s", _OURS),
    "peak_vgrf_bw": Threshold(1.35, 1.6, "BW", "DESIGN.md: walking peak vertical GRF about 1.0-1.3 BW (±5 %)", pass_min=0.95, warn_min=0.8),
    "grf_vs_plates_rmse_pct_bw": Threshold(5.0, 10.0, "% BW", _OURS),
}
# Healthy walking peaks (VeryFast band, Schwartz et al. 2008): moments N m/kg, powers W/kg
REFERENCE_PEAKS = {
    "hip_flexion": (1.969, 3.367), "hip_adduction": (0.794, None),
    "knee_flexion": (0.900, 3.637), "ankle_dorsiflexion": (1.583, 5.192),
}


@dataclass(frozen=True)
class AuditResult:
    """The audit of one gait.

    name: label; metrics: JSON-ready numbers (SI-derived units in the key names; None when not
    applicable); verdicts: metric -> "pass"/"warn"/"fail" and "overall" (the worst);
    series: t [N] (s), q [N, 21], tau [N, 15] (N m), residual_force [N, 3] (N, world),
    residual_moment [N, 3] (N m about the COM, world), residual_moment_pelvis [N, 3] (about the
    pelvis origin), grf_l/grf_r [N, 3] (N on the subject), cop_l/cop_r [N, 3] (m, NaN without
    load), free_moment_l/r [N] (N m), contact_force [N, 8, 3], sphere_height [N, 8] (m),
    com [N, 3] (m), and measured_grf [N, 3] when there are force plates. For a marker trial the
    N frames are the analysed ones (the IK's segments, t their times in the file), with q_raw
    [N, 21] and segment [N] (index of each frame's segment).
    """

    name: str
    metrics: dict
    verdicts: dict[str, str]
    series: dict[str, np.ndarray] = field(repr=False)
    kind: str = "rollout"
    marker_names: tuple[str, ...] = ()
    markers: np.ndarray | None = field(default=None, repr=False)  # [N, M, 3] (m)
    rate_hz: float = 0.0
    mass_kg: float = 75.0
    events: tuple = ()  # gait events of a trial (gaitdrake.io.records.GaitEvent)

    def to_json(self) -> dict:
        return {"name": self.name, "kind": self.kind, **self.metrics, "verdicts": self.verdicts}


class _Dynamics:
    """Equation-of-motion terms and foot-sphere kinematics on one plant context."""

    def __init__(self, skeleton):
        self.sk = skeleton
        self.plant = skeleton.plant
        self.ctx = self.plant.CreateDefaultContext()
        self.forces = MultibodyForces(self.plant)
        self._qps: dict = {}  # (spheres, μ) -> _ContactQP, built on first use
        self.damping = skeleton.damping_v()
        self.bodies = [self.plant.get_body(s.body_index) for s in skeleton.foot_spheres]

    def generalized(self, q, v, vdot, v_damping=None) -> np.ndarray:
        """[21] M(q) v̇ + C(q, v) v − τ_g(q) + D v_damping (N m or N); v_damping defaults to v."""
        self.plant.SetPositions(self.ctx, q)
        self.plant.SetVelocities(self.ctx, v)
        Mvdot_Cv = self.plant.CalcInverseDynamics(self.ctx, vdot, self.forces)
        vd = v if v_damping is None else v_damping
        return Mvdot_Cv - self.plant.CalcGravityGeneralizedForces(self.ctx) + self.damping * vd

    def spheres(self, q) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """q [21] -> (lowest points p_WC [8, 3] (m), R_WB [8, 3, 3], p_WB [8, 3]) of the foot spheres."""
        self.plant.SetPositions(self.ctx, q)
        p, R, o = np.empty((8, 3)), np.empty((8, 3, 3)), np.empty((8, 3))
        for i, (s, b) in enumerate(zip(self.sk.foot_spheres, self.bodies)):
            X = self.plant.EvalBodyPoseInWorld(self.ctx, b)
            R[i], o[i] = X.rotation().matrix(), X.translation()
            p[i] = X.multiply(s.p_BS) - np.array([0.0, 0.0, s.radius])
        return p, R, o

    def contact_qp(self, n: int, mu: float) -> "_ContactQP":
        """The contact-force QP for n spheres and friction μ, built on first use."""
        if (n, mu) not in self._qps:
            self._qps[n, mu] = _ContactQP(n, mu)
        return self._qps[n, mu]

    def contact_jacobian(self, q, i: int, p_WC) -> np.ndarray:
        """[3, 21] translational Jacobian (w.r.t. v) of the point of sphere i's body at p_WC (m)."""
        self.plant.SetPositions(self.ctx, q)
        X = self.plant.EvalBodyPoseInWorld(self.ctx, self.bodies[i])
        w = self.plant.world_frame()
        return self.plant.CalcJacobianTranslationalVelocity(
            self.ctx, JacobianWrtVariable.kV, self.bodies[i].body_frame(),
            X.inverse().multiply(p_WC), w, w)


def estimate_contact_forces(dyn: _Dynamics, q, h, p_WC, heights, mu: float,
                            regularizer: float = 1e-6, candidates=None) -> np.ndarray:
    """QP for one frame: contact forces [8, 3] (N, world, on the feet) minimising the base residual.

    h [21]: M v̇ + C v − τ_g + D v; p_WC [8, 3] sphere lowest points; heights [8] (m);
    candidates [8] bool: spheres allowed to carry force (default: those within
    `CONTACT_WINDOW_M` of the ground). Forces lie in Lorentz friction cones. The regulariser grows
    with a sphere's height, so that among equally good splits the lowest spheres carry the load.
    """
    L = dyn.sk.layout
    base = np.concatenate([L.base_w_v, L.base_v_v])
    allowed = heights <= CONTACT_WINDOW_M if candidates is None else np.asarray(candidates, bool)
    n = len(heights)
    f = np.zeros((n, 3))
    if not allowed.any():
        return f
    A = np.zeros((len(base), 3 * n))  # spheres that may not carry force keep zero columns
    for i in np.flatnonzero(allowed):
        A[:, 3 * i:3 * i + 3] = dyn.contact_jacobian(q, i, p_WC[i]).T[base]
    b = h[base]
    # ‖A x − b‖² + Σ w_i ‖f_i‖² as ½ xᵀQx + cᵀx; at the window's edge a 500 N force costs
    # as much as a 5 N residual
    w = regularizer + 1e-4 * (np.clip(heights, 0, None) / CONTACT_WINDOW_M) ** 2
    Q = A.T @ A + np.diag(np.repeat(w, 3))
    qp = dyn.contact_qp(n, mu)
    f[:] = qp.solve(2.0 * Q, -2.0 * A.T @ b, allowed).reshape(n, 3)
    return f


class _ContactQP:
    """The contact-force QP of `estimate_contact_forces`, built once (n spheres, friction μ) and
    updated per frame: the cost's coefficients, and bounds that pin to zero the force of every
    sphere not allowed to carry any (zero lies in its cone)."""

    def __init__(self, n: int, mu: float):
        self.prog = MathematicalProgram()
        self.x = self.prog.NewContinuousVariables(3 * n, "f")
        self.cost = self.prog.AddQuadraticCost(np.eye(3 * n), np.zeros(3 * n), self.x,
                                               is_convex=True)
        cone = np.array([[0.0, 0.0, mu], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
        for j in range(n):
            self.prog.AddLorentzConeConstraint(cone, np.zeros(3), self.x[3 * j:3 * j + 3])
        self.box = self.prog.AddBoundingBoxConstraint(np.zeros(3 * n), np.zeros(3 * n), self.x)
        self.solver = ClarabelSolver()

    def solve(self, Q: np.ndarray, c: np.ndarray, allowed: np.ndarray) -> np.ndarray:
        """Q [3n, 3n], c [3n], allowed [n] bool -> forces [3n] (N)."""
        self.cost.evaluator().UpdateCoefficients(Q, c)
        lim = np.repeat(np.where(allowed, np.inf, 0.0), 3)
        self.box.evaluator().set_bounds(-lim, lim)
        result = self.solver.Solve(self.prog)
        if not result.is_success():
            raise DataError(f"contact-force QP failed ({result.get_solution_result()})")
        return result.GetSolution(self.x)


def _foot_loads(f, p, sides) -> dict[str, np.ndarray]:
    """Per foot: grf [N, 3], cop [N, 3] on z = 0 (NaN when F_z < 10 N), free moment [N] (N m)."""
    out = {}
    for side in ("l", "r"):
        idx = [i for i, s in enumerate(sides) if s == side]
        F = f[:, idx].sum(axis=1)
        M = np.cross(np.nan_to_num(p[:, idx]), f[:, idx]).sum(axis=1)
        cop = np.full_like(F, np.nan)
        loaded = F[:, 2] > 10.0
        cop[loaded, 0] = -M[loaded, 1] / F[loaded, 2]
        cop[loaded, 1] = M[loaded, 0] / F[loaded, 2]
        cop[loaded, 2] = 0.0
        tz = np.where(loaded, M[:, 2] - (np.nan_to_num(cop[:, 0]) * F[:, 1]
                                         - np.nan_to_num(cop[:, 1]) * F[:, 0]), 0.0)
        out[f"grf_{side}"], out[f"cop_{side}"], out[f"free_moment_{side}"] = F, cop, tz
    return out


def _skating(p_WC, R, o, contact, segments):
    """Slip of the foot material point under each contacting sphere between adjacent frames of a
    segment.

    p_WC [N, 8, 3], R [N, 8, 3, 3], o [N, 8, 3] sphere lowest points and body poses; contact
    [N, 8] bool; segments: frame ranges (start, stop) whose neighbours are adjacent in time.
    Returns per-pair horizontal slips [K] (m).
    """
    slips = []
    for a, b in segments:
        for k in range(a, b - 1):
            for i in np.flatnonzero(contact[k] & contact[k + 1]):
                p_B = R[k, i].T @ (p_WC[k, i] - o[k, i])  # the foot point touching at frame k
                moved = R[k + 1, i] @ p_B + o[k + 1, i] - p_WC[k, i]
                slips.append(float(np.hypot(moved[0], moved[1])))
    return np.asarray(slips)


def _rms(x):
    return float(np.sqrt(np.mean(np.sum(x**2, axis=-1)))) if len(x) else 0.0


def _second_derivative(x: np.ndarray, rate_hz: float, segments) -> np.ndarray:
    """d²x/dt² of x [N] by central differences inside each segment (0 on segments < 3 frames)."""
    out = np.zeros_like(x)
    for a, b in segments:
        if b - a > 2:
            d = np.gradient(x[a:b], 1 / rate_hz, edge_order=2)
            out[a:b] = np.gradient(d, 1 / rate_hz, edge_order=2)
    return out


def _residual_metrics(sk, q, com, f, residual_w) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray]:
    """Residual force and moment (about the COM) figures; f [N, 8, 3], residual_w [N, 6].
    -> (metrics, moment about the COM [N, 3], about the pelvis origin [N, 3], force [N, 3])."""
    W = sk.weight_n
    M_pelvis, F_res = residual_w[:, :3], residual_w[:, 3:]
    # moment about the COM: M_C = M_P + (p_P − p_C) × F
    M_com = M_pelvis + np.cross(q[:, sk.layout.base_xyz_q] - com, F_res)
    F_ext = f.sum(axis=1)
    peak_ext = float(np.max(np.linalg.norm(F_ext, axis=1))) if len(q) else 0.0
    com_height = float(np.mean(com[:, 2]))
    rf = np.linalg.norm(F_res, axis=1)
    rm = np.linalg.norm(M_com, axis=1)
    m = {
        "residual_force_peak_n": float(rf.max()), "residual_force_rms_n": _rms(F_res),
        "residual_force_peak_pct_bw": float(100 * rf.max() / W),
        "residual_force_pct_peak_external": float(100 * rf.max() / peak_ext) if peak_ext > 0 else None,
        "residual_moment_peak_nm": float(rm.max()), "residual_moment_rms_nm": _rms(M_com),
        "residual_moment_pct_com_height_peak_external":
            float(100 * rm.max() / (com_height * peak_ext)) if peak_ext > 0 else None,
        "peak_external_force_n": peak_ext,
    }
    return m, M_com, M_pelvis, F_res


def _contact_metrics(f, mu: float) -> dict:
    """Unilateral contact and friction-cone figures of the contact forces f [N, 8, 3] (N)."""
    m = {}
    fn = f[..., 2]
    ft = np.linalg.norm(f[..., :2], axis=-1)
    loaded = np.linalg.norm(f, axis=-1) > MIN_FORCE_N
    pushing = loaded & (fn > 0)
    # the ground can only push: a pulling sample is its own violation, not a cone ratio
    m["ground_pull_max_n"] = float(np.clip(-fn[loaded], 0, None).max()) if loaded.any() else 0.0
    ratio = ft[pushing] / (mu * fn[pushing])
    m["friction_cone_violation"] = float(np.clip(ratio - 1, 0, None).max()) if ratio.size else 0.0
    bad = np.count_nonzero(ratio > 1 + 1e-3) + np.count_nonzero(loaded & (fn <= 0))
    m["friction_cone_violation_pct_samples"] = float(100 * bad / loaded.sum()) if loaded.any() else 0.0
    return m


def _ground_metrics(heights, com_z, p_WC, R, o, skate_contact, rate_hz, segments):
    """Penetration, floating and foot-skate figures; -> (metrics, supported [N] bool)."""
    m = {}
    lowest = heights.min(axis=1)
    m["penetration_max_mm"] = float(max(0.0, -lowest.min()) * 1e3)
    # the body needs support where its COM is not in free fall
    supported = _second_derivative(com_z, rate_hz, segments) + GRAVITY > SUPPORT_ACCEL_FRACTION * GRAVITY
    floating = supported & (lowest > FLOAT_TOLERANCE_M)
    m["floating_max_mm"] = float(lowest[floating].max() * 1e3) if floating.any() else 0.0
    m["floating_frames_pct"] = float(100 * floating.mean())
    slips = _skating(p_WC, R, o, skate_contact, segments)
    limit = SKATE_SPEED_M_S / rate_hz
    m["foot_skate_mm_per_frame"] = float(slips.mean() * 1e3) if slips.size else 0.0
    m["foot_skate_peak_mm_per_frame"] = float(slips.max() * 1e3) if slips.size else 0.0
    m["foot_skate_pct_contact"] = float(100 * np.mean(slips > limit)) if slips.size else 0.0
    return m, supported


def _metrics(sk, *, t, q, qdot_joint, tau, f, p_force, heights, p_WC, R, o, skate_contact,
             residual_w, rate_hz, mu, segments=None) -> tuple[dict, dict]:
    """Metrics shared by rollouts and trials over N frames; returns (metrics, series).

    segments: frame ranges (start, stop) of runs adjacent in time (default: all N frames), so
    that time derivatives and frame-to-frame slips never cross a gap.
    """
    L = sk.layout
    n = q.shape[0]
    segments = ((0, n),) if segments is None else tuple(segments)
    com = center_of_mass(sk, q).reshape(-1, 3)
    m = {"num_frames": int(n), "rate_hz": float(rate_hz), "mu": float(mu),
         "mass_kg": float(sk.mass_kg), "height_m": float(sk.subject.height_m)}
    residual, M_com, M_pelvis, F_res = _residual_metrics(sk, q, com, f, residual_w)
    m.update(residual)
    ground, supported = _ground_metrics(heights, com[:, 2], p_WC, R, o, skate_contact, rate_hz,
                                        segments)
    m.update(ground)
    m.update(_contact_metrics(f, mu))
    qj = q[:, L.joint_q]
    exceed = np.clip(qj - sk.joint_upper, 0, None) + np.clip(sk.joint_lower - qj, 0, None)
    m["joint_limit_violation_deg_s"] = float(np.degrees(exceed.sum()) / rate_hz)
    power = tau * qdot_joint
    m["peak_joint"] = {name: {"torque_nm_per_kg": float(np.abs(tau[:, j]).max() / sk.mass_kg),
                              "power_w_per_kg": float(np.abs(power[:, j]).max() / sk.mass_kg)}
                       for j, name in enumerate(JOINTS)}
    m["peak_vgrf_bw"] = float(f.sum(axis=1)[:, 2].max() / sk.weight_n) if n else 0.0
    series = {"t": t, "q": q, "tau": tau, "residual_force": F_res, "residual_moment": M_com,
              "residual_moment_pelvis": M_pelvis, "contact_force": f, "sphere_height": heights,
              "com": com, "power": power, "supported": supported}
    series.update(_foot_loads(f, p_force, [s.side for s in sk.foot_spheres]))
    return m, series


def plate_rmse_pct_bw(m: dict) -> float | None:
    """The largest per-axis RMSE (% BW) of the plate comparison in metrics m, or None when no
    comparison was made."""
    g = m.get("grf_vs_plates")
    return max(g["rmse_pct_bw"].values()) if g and "rmse_pct_bw" in g else None


def _verdicts(m: dict) -> dict[str, str]:
    v = {}
    for key, th in THRESHOLDS.items():
        value = plate_rmse_pct_bw(m) if key == "grf_vs_plates_rmse_pct_bw" else m.get(key)
        if value is not None:
            v[key] = th.verdict(float(value))
    for base, (tq, pw) in REFERENCE_PEAKS.items():
        for side in ("l", "r"):
            p = m["peak_joint"][f"{base}_{side}"]
            v[f"peak_torque_{base}_{side}"] = Threshold(tq, 2 * tq, "N m/kg", _SCHWARTZ).verdict(p["torque_nm_per_kg"])
            if pw is not None:
                v[f"peak_power_{base}_{side}"] = Threshold(pw, 2 * pw, "W/kg", _SCHWARTZ).verdict(p["power_w_per_kg"])
    order = {"pass": 0, "warn": 1, "fail": 2}
    v["overall"] = max(v.values(), key=order.__getitem__) if v else "pass"
    return v


def _rollout_dynamics(dyn: _Dynamics, x, cf, cp, dt: float) -> dict:
    """Per step k of a rollout: residual base wrench [T, 6], joint torques [T, 15], sphere lowest
    points / heights / poses, and the force application points [T, 8, 3]."""
    L = dyn.sk.layout
    T = cf.shape[0]
    q, v = x[:, :L.nq], x[:, L.nq:]
    base = np.concatenate([L.base_w_v, L.base_v_v])
    out = {"res": np.empty((T, 6)), "tau": np.empty((T, L.nu)), "p_low": np.empty((T, 8, 3)),
           "R": np.empty((T, 8, 3, 3)), "o": np.empty((T, 8, 3)), "p_force": np.empty((T, 8, 3))}
    for k in range(T):
        out["p_low"][k], out["R"][k], out["o"][k] = dyn.spheres(q[k])
        # a force without a recorded point acts at the sphere's lowest point
        out["p_force"][k] = np.where(np.isfinite(cp[k]), cp[k], out["p_low"][k])
        h = dyn.generalized(q[k], v[k], (v[k + 1] - v[k]) / dt, v_damping=v[k + 1])
        Jf = np.zeros(L.nv)
        for i in np.flatnonzero(np.linalg.norm(cf[k], axis=1) > 0):
            Jf += dyn.contact_jacobian(q[k], i, out["p_force"][k, i]).T @ cf[k, i]
        gen = h - Jf
        out["res"][k], out["tau"][k] = gen[base], gen[L.joint_v]
    out["heights"] = out["p_low"][..., 2]
    return out


def audit_rollout(rollout, *, mu: float = 0.8, name: str = "rollout") -> AuditResult:
    """Audit one of our `Rollout`s (x [T+1, 42], contact_force [T, 8, 3]): N = T frames.

    Uses the recorded contact forces and points; the residual checks the whole pipeline.
    """
    x, cf, cp = np.asarray(rollout.x, float), np.asarray(rollout.contact_force, float), np.asarray(rollout.contact_point, float)
    sk = load(Subject(height_m=rollout.height_m, mass_kg=rollout.mass_kg), dt=float(rollout.dt))
    L = sk.layout
    T = cf.shape[0]
    if x.shape[1] != L.nx:
        raise DataError(f"{name}: x has {x.shape[1]} columns, the skeleton has {L.nx} states")
    if cf.shape != (T, 8, 3) or cp.shape != (T, 8, 3):
        raise DataError(f"{name}: contact_force/contact_point must be [T, 8, 3], got {cf.shape}, {cp.shape}")
    if T < 2 or not np.isfinite(x).all() or not np.isfinite(cf).all():
        raise DataError(f"{name}: need ≥ 2 finite steps (x, contact_force)")
    dt = float(rollout.dt)
    d = _rollout_dynamics(_Dynamics(sk), x, cf, cp, dt)
    contact = np.linalg.norm(cf, axis=2) > MIN_FORCE_N
    m, series = _metrics(sk, t=np.arange(T) * dt, q=x[:T, :L.nq], qdot_joint=x[1:, L.nq:][:, L.joint_v],
                         tau=d["tau"], f=cf, p_force=d["p_force"], heights=d["heights"],
                         p_WC=d["p_force"], R=d["R"], o=d["o"], skate_contact=contact,
                         residual_w=d["res"], rate_hz=1.0 / dt, mu=mu)
    u = np.asarray(rollout.u, float)
    if u.shape == d["tau"].shape:
        m["torque_vs_commanded_max_nm"] = float(np.abs(d["tau"] - u).max())
    m["grf_vs_plates"] = None
    m["measured_peak_vgrf_bw"] = None
    m["ik_marker_rmse_cm"] = None
    markers = np.asarray(rollout.markers, float)
    markers = markers[:T] if markers.ndim == 3 else None
    names = tuple(rollout.marker_names)
    if not names and markers is not None and markers.shape[1] == len(MARKERS):
        names = MARKERS  # rollouts of the model's own marker frames
    return AuditResult(name=name, metrics=m, verdicts=_verdicts(m), series=series, kind="rollout",
                       marker_names=names, markers=markers,
                       rate_hz=1.0 / dt, mass_kg=sk.mass_kg)


PLATE_FOOT_M = 0.15  # a foot is on a plate when its COP is this close to the plate COP (under the ~0.18 m stance width)
# ... or, for a plate no foot is that close to, the nearest loaded foot within about a foot length
# (an estimated COP may sit anywhere under the foot while the measured one rolls heel to toe)
PLATE_FOOT_FAR_M = 0.30
PLATE_LOADED_N = 20.0  # a plate sample (or an estimated foot force) is loaded above this vertical force


def _resample(t: np.ndarray, tp: np.ndarray, a: np.ndarray) -> np.ndarray:
    """a [Tp, 3] sampled at tp -> [N, 3] at t, interpolating each axis over its finite samples
    (0 where an axis has none)."""
    out = np.zeros((len(t), 3))
    for c in range(3):
        ok = np.isfinite(a[:, c])
        if ok.any():
            out[:, c] = np.interp(t, tp[ok], a[ok, c])
    return out


def _plate_peaks(fp, weight_n: float) -> dict:
    """Per plate and overall the measured peak vertical force on the body, in body weights."""
    fz = np.nan_to_num(fp.grf[..., 2], nan=-np.inf).max(axis=1)  # [P]
    peaks = [float(v / weight_n) if np.isfinite(v) else None for v in fz]
    finite = [p for p in peaks if p is not None]
    return {"plates": int(fp.grf.shape[0]), "plate_peak_vgrf_bw": peaks,
            "measured_peak_vgrf_bw": max(finite) if finite else None}


def _unloaded_reason(fp, t) -> str:
    """Why no plate sample at the analysed frame times t [N] counts as loaded."""
    fz = fp.grf[..., 2]
    if not np.isfinite(fz).any():
        return "the force plates hold no finite vertical force"
    hi, lo = float(np.nanmax(fz)), float(np.nanmin(fz))
    if hi <= PLATE_LOADED_N:
        why = (f"no plate sample has a vertical force on the body above {PLATE_LOADED_N:g} N "
               f"(range {lo:.0f} to {hi:.0f} N)")
        if lo < -PLATE_LOADED_N:
            why += "; the plates seem to give the force on the plate, not on the body"
        return why
    return (f"the plates are loaded (peak {hi:.0f} N) only outside the analysed frames "
            f"{t[0]:.2f}-{t[-1]:.2f} s" if len(t) else "no frame was analysed")


def _feet_on_plates(series, cops: list[np.ndarray], loaded: list[np.ndarray]) -> list[np.ndarray]:
    """Which estimated feet stand on which plate, per frame. cops, loaded: per plate the COP
    [N, 3] (m) and loaded [N] bool at the frame times. -> per plate [N, 2] bool (l, r foot).

    A loaded foot is on a loaded plate whose COP is within PLATE_FOOT_M of the foot's estimated
    COP; a loaded plate no foot is that close to takes the nearest loaded foot within
    PLATE_FOOT_FAR_M that is not already on another plate.
    """
    feet = [(series[f"grf_{s}"][:, 2] > PLATE_LOADED_N, np.nan_to_num(series[f"cop_{s}"][:, :2], nan=1e9))
            for s in ("l", "r")]
    dist = [np.stack([np.linalg.norm(c - cop[:, :2], axis=1) for _, c in feet], axis=1)
            for cop in cops]  # per plate [N, 2]
    foot_loaded = np.stack([ok for ok, _ in feet], axis=1)
    on = [(d < PLATE_FOOT_M) & foot_loaded & ld[:, None] for d, ld in zip(dist, loaded)]
    taken = np.any(on, axis=0) if on else np.zeros_like(foot_loaded)
    for d, ld, o in zip(dist, loaded, on):
        far = np.where(foot_loaded & ~taken & (d < PLATE_FOOT_FAR_M), d, np.inf)
        pick = ld & ~o.any(axis=1) & np.isfinite(far.min(axis=1))
        o[pick, np.argmin(far[pick], axis=1)] = True
    return on


def _plates_vs(trial, t, series, weight_n):
    """Compare estimated and measured GRF plate by plate, resampled to the analysed frame times t [N].

    Each loaded plate sample (F_z > PLATE_LOADED_N) is compared with the summed estimated GRF of
    the feet on that plate (`_feet_on_plates`; zero if none), so steps off the plates do not
    count. Returns (None without plates, else {"plates", "plate_peak_vgrf_bw",
    "measured_peak_vgrf_bw"} plus either "rmse_pct_bw", "correlation", "samples" or a "reason"
    why no comparison was made; measured total GRF [N, 3] or None).
    """
    fp = trial.force_plates
    if fp is None:
        return None, None
    if fp.grf.size == 0:
        return {"plates": int(fp.grf.shape[0]), "reason": "the force-plate record holds no samples",
                "plate_peak_vgrf_bw": [], "measured_peak_vgrf_bw": None}, None
    out = _plate_peaks(fp, weight_n)
    tp = np.arange(fp.grf.shape[1]) / fp.rate_hz
    grfs = [_resample(t, tp, fp.grf[p]) for p in range(fp.grf.shape[0])]
    cops = [_resample(t, tp, fp.cop[p]) for p in range(fp.grf.shape[0])]
    loaded = [g[:, 2] > PLATE_LOADED_N for g in grfs]
    on = _feet_on_plates(series, cops, loaded)
    feet = np.stack([series["grf_l"], series["grf_r"]], axis=1)  # [N, 2, 3]
    meas = np.concatenate([g[ld] for g, ld in zip(grfs, loaded)])
    est = np.concatenate([(feet * o[..., None]).sum(axis=1)[ld] for o, ld in zip(on, loaded)])
    total = sum(grfs)
    if meas.shape[0] == 0:
        out["reason"] = _unloaded_reason(fp, t)
        return out, total
    out.update({"rmse_pct_bw": {}, "correlation": {}, "samples": int(meas.shape[0])})
    for c, ax in enumerate("xyz"):
        out["rmse_pct_bw"][ax] = float(100 * np.sqrt(np.mean((est[:, c] - meas[:, c]) ** 2)) / weight_n)
        sd = est[:, c].std() * meas[:, c].std()
        out["correlation"][ax] = float(np.corrcoef(est[:, c], meas[:, c])[0, 1]) if sd > 1e-9 else None
    return out, total


def _trial_dynamics(dyn: _Dynamics, ik, frames: np.ndarray, segments, mu: float) -> dict:
    """Contact-force QP and inverse dynamics of the analysed frames (indices `frames` [N] into
    the IK result; `segments` their local runs). -> contact forces f [N, 8, 3], residual base
    wrench [N, 6], joint torques [N, 15], sphere lowest points / heights / poses, speeds [N, 8]."""
    L = dyn.sk.layout
    N = len(frames)
    base = np.concatenate([L.base_w_v, L.base_v_v])
    q, v, vdot = ik.q[frames], ik.v[frames], ik.vdot[frames]
    d = {"f": np.zeros((N, 8, 3)), "res": np.empty((N, 6)), "tau": np.empty((N, L.nu)),
         "p_low": np.empty((N, 8, 3)), "R": np.empty((N, 8, 3, 3)), "o": np.empty((N, 8, 3))}
    for k in range(N):
        d["p_low"][k], d["R"][k], d["o"][k] = dyn.spheres(q[k])
    d["heights"] = d["p_low"][..., 2]
    d["speed"] = np.zeros((N, 8))
    for a, b in segments:
        if b - a > 1:
            d["speed"][a:b] = np.linalg.norm(np.gradient(d["p_low"][a:b, :, :2], 1.0 / ik.rate_hz,
                                                         axis=0), axis=-1)
    candidates = (d["heights"] <= CONTACT_WINDOW_M) & (d["speed"] <= CONTACT_SPEED_M_S)
    for k in range(N):
        h = dyn.generalized(q[k], v[k], vdot[k])
        d["f"][k] = estimate_contact_forces(dyn, q[k], h, d["p_low"][k], d["heights"][k], mu,
                                            candidates=candidates[k])
        Jf = sum((dyn.contact_jacobian(q[k], i, d["p_low"][k, i]).T @ d["f"][k, i]
                  for i in np.flatnonzero(np.abs(d["f"][k]).sum(axis=1) > 0)), np.zeros(L.nv))
        gen = h - Jf
        d["res"][k], d["tau"][k] = gen[base], gen[L.joint_v]
    return d


def _local_segments(segments) -> tuple[tuple[int, int], ...]:
    """Frame ranges of the trial -> the same runs as ranges into the concatenated analysed frames."""
    out, n = [], 0
    for a, b in segments:
        out.append((n, n + b - a))
        n += b - a
    return tuple(out)


def _ik_metrics(ik, trial) -> dict:
    """What the IK did: marker RMSE, convergence, the analysed segments of the trial, and the
    model markers it never saw (absent from the trial or masked in every frame)."""
    analysed = ik.analysed
    seen = {n for n, col in zip(trial.marker_names, trial.mask.T) if col.any()}
    return {
        "ik_marker_rmse_cm": float(ik.marker_rmse_m * 100),
        "ik_converged_pct": float(100 * ik.converged[analysed].mean()),
        "frames_in_file": int(len(analysed)),
        "frames_analysed_pct": float(100 * analysed.mean()),
        "segments": [{"start_s": a / ik.rate_hz, "stop_s": (b - 1) / ik.rate_hz, "frames": b - a}
                     for a, b in ik.segments],
        "ik_markers_missing": [n for n in MARKERS if n not in seen],
    }


def audit_trial(trial, *, mu: float = 0.8, name: str | None = None, skeleton=None,
                smooth_hz: float | None = 6.0) -> AuditResult:
    """Audit a marker `Trial` (p_WM [T, M, 3]): IK, then per-frame contact-force QP on the
    analysed frames (N of the T frames, in the IK's segments; see `gaitdrake.body.ik`)."""
    name = name or (Path(trial.source).name if trial.source else "trial")
    if trial.num_frames < 3:
        raise DataError(f"{name}: need at least 3 frames, got {trial.num_frames}")
    sk = skeleton or load(subject_of(trial))
    try:
        ik = trial_ik(trial, sk, smooth_hz=smooth_hz)
    except DataError as e:
        raise DataError(f"{name}: {e}") from None
    L = sk.layout
    frames = np.flatnonzero(ik.analysed)
    segments = _local_segments(ik.segments)
    d = _trial_dynamics(_Dynamics(sk), ik, frames, segments, mu)
    skate = (d["heights"] <= SKATE_CONTACT_M) & (d["speed"] <= SKATE_MAX_SPEED_M_S)
    m, series = _metrics(sk, t=ik.times[frames], q=ik.q[frames],
                         qdot_joint=ik.v[frames][:, L.joint_v], tau=d["tau"], f=d["f"],
                         p_force=d["p_low"], heights=d["heights"], p_WC=d["p_low"], R=d["R"],
                         o=d["o"], skate_contact=skate, residual_w=d["res"],
                         rate_hz=trial.rate_hz, mu=mu, segments=segments)
    m["grf_vs_plates"], measured = _plates_vs(trial, series["t"], series, sk.weight_n)
    m["measured_peak_vgrf_bw"] = (None if m["grf_vs_plates"] is None
                                  else m["grf_vs_plates"]["measured_peak_vgrf_bw"])
    if measured is not None:
        series["measured_grf"] = measured
    m.update(_ik_metrics(ik, trial))
    # without height/mass in the file the reference subject (1.75 m, 75 kg) is assumed
    m["subject_from_file"] = skeleton is None and bool(trial.height_m and trial.mass_kg)
    series["q_raw"] = ik.q_raw[frames]
    series["segment"] = np.repeat(np.arange(len(segments)), [b - a for a, b in segments])
    return AuditResult(name=name, metrics=m, verdicts=_verdicts(m), series=series, kind="trial",
                       marker_names=tuple(trial.marker_names), markers=trial.p_WM,
                       rate_hz=trial.rate_hz, mass_kg=sk.mass_kg, events=tuple(trial.events))


def audit_path(path, *, mu: float = 0.8, skeleton=None, **read_options) -> AuditResult:
    """Audit a file: `.npz` (our Rollout, on the skeleton it was simulated with) or `.c3d`/`.trc`
    (marker trial, read by `gaitdrake.io.mocap.read_trial` with `read_options`, e.g.
    mapping=FILE.toml; on `skeleton`, e.g. a calibrated subject's, else scaled by the trial's
    height and mass)."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return audit_rollout(Rollout.load(path), mu=mu, name=path.name)
    if suffix in (".c3d", ".trc"):
        return audit_trial(read_trial(path, **read_options), mu=mu, name=path.name,
                           skeleton=skeleton)
    raise DataError(f"{path}: unsupported file type {suffix!r} (expected .npz, .c3d or .trc)")

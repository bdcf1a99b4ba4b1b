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
  explicit, joint damping implicit), with the contact force of step k acting at q_k. Measured:
  residual ≤ 5e-5 N on a squatting rollout; with the bias at v_{k+1} instead it was up to 6 N.

Thresholds (pass/warn/fail) are in `THRESHOLDS` with their sources (DESIGN.md, "Physics-consistency
audit: accepted numbers"); where the literature gives none, the value is a gaitdrake convention and
is labelled so.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from gaitdrake.errors import DataError
from gaitdrake.body.skeleton import GRAVITY, JOINTS, MARKERS, Subject, center_of_mass, load, subject_of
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
    com [N, 3] (m), and measured_grf [N, 3] when there are force plates.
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
        from pydrake.multibody.tree import MultibodyForces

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
        from pydrake.multibody.tree import JacobianWrtVariable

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
        from pydrake.solvers import ClarabelSolver, MathematicalProgram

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


def _skating(p_WC, R, o, contact):
    """Slip of the foot material point under each contacting sphere between adjacent frames.

    p_WC [N, 8, 3], R [N, 8, 3, 3], o [N, 8, 3] sphere lowest points and body poses; contact
    [N, 8] bool. Returns per-pair horizontal slips [K] (m).
    """
    slips = []
    for k in range(p_WC.shape[0] - 1):
        for i in np.flatnonzero(contact[k] & contact[k + 1]):
            p_B = R[k, i].T @ (p_WC[k, i] - o[k, i])  # the foot point touching at frame k
            moved = R[k + 1, i] @ p_B + o[k + 1, i] - p_WC[k, i]
            slips.append(float(np.hypot(moved[0], moved[1])))
    return np.asarray(slips)


def _rms(x):
    return float(np.sqrt(np.mean(np.sum(x**2, axis=-1)))) if len(x) else 0.0


def _metrics(sk, *, t, q, qdot_joint, tau, f, p_force, heights, p_WC, R, o, skate_contact,
             residual_w, rate_hz, mu) -> tuple[dict, dict]:
    """Metrics shared by rollouts and trials; returns (metrics, series)."""
    L = sk.layout
    W = sk.weight_n
    n = q.shape[0]
    com = center_of_mass(sk, q).reshape(-1, 3)
    M_pelvis, F_res = residual_w[:, :3], residual_w[:, 3:]
    # moment about the COM: M_C = M_P + (p_P − p_C) × F
    M_com = M_pelvis + np.cross(q[:, L.base_xyz_q] - com, F_res)
    F_ext = f.sum(axis=1)
    peak_ext = float(np.max(np.linalg.norm(F_ext, axis=1))) if n else 0.0
    com_height = float(np.mean(com[:, 2]))
    rf = np.linalg.norm(F_res, axis=1)
    rm = np.linalg.norm(M_com, axis=1)
    m = {
        "num_frames": int(n), "rate_hz": float(rate_hz), "mu": float(mu),
        "mass_kg": float(sk.mass_kg), "height_m": float(sk.subject.height_m),
        "residual_force_peak_n": float(rf.max()), "residual_force_rms_n": _rms(F_res),
        "residual_force_peak_pct_bw": float(100 * rf.max() / W),
        "residual_force_pct_peak_external": float(100 * rf.max() / peak_ext) if peak_ext > 0 else None,
        "residual_moment_peak_nm": float(rm.max()), "residual_moment_rms_nm": _rms(M_com),
        "residual_moment_pct_com_height_peak_external":
            float(100 * rm.max() / (com_height * peak_ext)) if peak_ext > 0 else None,
        "peak_external_force_n": peak_ext,
    }
    lowest = heights.min(axis=1)
    m["penetration_max_mm"] = float(max(0.0, -lowest.min()) * 1e3)
    # the body needs support where its COM is not in free fall
    acc_z = (np.gradient(np.gradient(com[:, 2], 1 / rate_hz, edge_order=2), 1 / rate_hz, edge_order=2)
             if n > 2 else np.zeros(n))
    supported = acc_z + GRAVITY > SUPPORT_ACCEL_FRACTION * GRAVITY
    floating = supported & (lowest > FLOAT_TOLERANCE_M)
    m["floating_max_mm"] = float(lowest[floating].max() * 1e3) if floating.any() else 0.0
    m["floating_frames_pct"] = float(100 * floating.mean())
    slips = _skating(p_WC, R, o, skate_contact)
    limit = SKATE_SPEED_M_S / rate_hz
    m["foot_skate_mm_per_frame"] = float(slips.mean() * 1e3) if slips.size else 0.0
    m["foot_skate_peak_mm_per_frame"] = float(slips.max() * 1e3) if slips.size else 0.0
    m["foot_skate_pct_contact"] = float(100 * np.mean(slips > limit)) if slips.size else 0.0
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
    qj = q[:, L.joint_q]
    exceed = np.clip(qj - sk.joint_upper, 0, None) + np.clip(sk.joint_lower - qj, 0, None)
    m["joint_limit_violation_deg_s"] = float(np.degrees(exceed.sum()) / rate_hz)
    power = tau * qdot_joint
    peaks = {}
    for name in JOINTS:
        j = JOINTS.index(name)
        peaks[name] = {"torque_nm_per_kg": float(np.abs(tau[:, j]).max() / sk.mass_kg),
                       "power_w_per_kg": float(np.abs(power[:, j]).max() / sk.mass_kg)}
    m["peak_joint"] = peaks
    m["peak_vgrf_bw"] = float(F_ext[:, 2].max() / W) if n else 0.0
    series = {"t": t, "q": q, "tau": tau, "residual_force": F_res, "residual_moment": M_com,
              "residual_moment_pelvis": M_pelvis, "contact_force": f, "sphere_height": heights,
              "com": com, "power": power, "supported": supported}
    series.update(_foot_loads(f, p_force, [s.side for s in sk.foot_spheres]))
    return m, series


def _verdicts(m: dict) -> dict[str, str]:
    v = {}
    for key, th in THRESHOLDS.items():
        value = m.get(key)
        if key == "grf_vs_plates_rmse_pct_bw":
            value = None if m.get("grf_vs_plates") is None else max(m["grf_vs_plates"]["rmse_pct_bw"].values())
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
    dyn = _Dynamics(sk)
    dt = float(rollout.dt)
    q, v = x[:, :L.nq], x[:, L.nq:]
    base = np.concatenate([L.base_w_v, L.base_v_v])
    res = np.empty((T, 6))
    tau = np.empty((T, L.nu))
    heights = np.empty((T, 8))
    p_low, R, o = np.empty((T, 8, 3)), np.empty((T, 8, 3, 3)), np.empty((T, 8, 3))
    p_force = np.empty((T, 8, 3))
    for k in range(T):
        p_low[k], R[k], o[k] = dyn.spheres(q[k])
        heights[k] = p_low[k, :, 2]
        # a force without a recorded point acts at the sphere's lowest point
        p_force[k] = np.where(np.isfinite(cp[k]), cp[k], p_low[k])
        h = dyn.generalized(q[k], v[k], (v[k + 1] - v[k]) / dt, v_damping=v[k + 1])
        Jf = np.zeros(L.nv)
        for i in np.flatnonzero(np.linalg.norm(cf[k], axis=1) > 0):
            Jf += dyn.contact_jacobian(q[k], i, p_force[k, i]).T @ cf[k, i]
        gen = h - Jf
        res[k], tau[k] = gen[base], gen[L.joint_v]
    contact = np.linalg.norm(cf, axis=2) > MIN_FORCE_N
    m, series = _metrics(sk, t=np.arange(T) * dt, q=q[:T], qdot_joint=v[1:, L.joint_v],
                         tau=tau, f=cf, p_force=p_force, heights=heights, p_WC=p_force, R=R, o=o,
                         skate_contact=contact, residual_w=res, rate_hz=1.0 / dt, mu=mu)
    u = np.asarray(rollout.u, float)
    if u.shape == tau.shape:
        m["torque_vs_commanded_max_nm"] = float(np.abs(tau - u).max())
    m["grf_vs_plates"] = None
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


def _plates_vs(trial, t, series, weight_n):
    """Compare estimated and measured GRF plate by plate, resampled to the frame times t [N].

    Each loaded plate sample (F_z > 20 N) is compared with the summed estimated GRF of the feet
    whose estimated COP lies within PLATE_FOOT_M of the plate's COP (zero if none), so steps off
    the plates do not count. Returns ({"rmse_pct_bw", "correlation", "samples"} or None,
    measured total GRF [N, 3] for plots, or None).
    """
    fp = trial.force_plates
    if fp is None or fp.grf.size == 0:
        return None, None
    tp = np.arange(fp.grf.shape[1]) / fp.rate_hz

    def resample(a):  # [Tp, 3] -> [N, 3]
        return np.stack([np.interp(t, tp, np.nan_to_num(a[:, c])) for c in range(3)], axis=1)

    meas_all, est_all = [], []
    for plate in range(fp.grf.shape[0]):
        grf, cop = resample(fp.grf[plate]), resample(fp.cop[plate])
        loaded = grf[:, 2] > 20.0
        est = np.zeros_like(grf)
        for side in ("l", "r"):
            F, c = series[f"grf_{side}"], series[f"cop_{side}"]
            near = (F[:, 2] > 20.0) & (np.linalg.norm(np.nan_to_num(c[:, :2], nan=1e9) - cop[:, :2], axis=1) < PLATE_FOOT_M)
            est[near] += F[near]
        meas_all.append(grf[loaded])
        est_all.append(est[loaded])
    meas, est = np.concatenate(meas_all), np.concatenate(est_all)
    total = sum(resample(fp.grf[p]) for p in range(fp.grf.shape[0]))
    if meas.shape[0] == 0:
        return None, total
    out = {"rmse_pct_bw": {}, "correlation": {}, "samples": int(meas.shape[0])}
    for c, ax in enumerate("xyz"):
        out["rmse_pct_bw"][ax] = float(100 * np.sqrt(np.mean((est[:, c] - meas[:, c]) ** 2)) / weight_n)
        sd = est[:, c].std() * meas[:, c].std()
        out["correlation"][ax] = float(np.corrcoef(est[:, c], meas[:, c])[0, 1]) if sd > 1e-9 else None
    return out, total


def audit_trial(trial, *, mu: float = 0.8, name: str | None = None, skeleton=None,
                smooth_hz: float | None = 6.0) -> AuditResult:
    """Audit a marker `Trial` (p_WM [T, M, 3]): IK, then per-frame contact-force QP (N = T frames)."""
    from gaitdrake.body.ik import trial_ik

    name = name or (Path(trial.source).name if trial.source else "trial")
    if trial.num_frames < 3:
        raise DataError(f"{name}: need at least 3 frames, got {trial.num_frames}")
    sk = skeleton or load(subject_of(trial))
    try:
        ik = trial_ik(trial, sk, smooth_hz=smooth_hz)
    except DataError as e:
        raise DataError(f"{name}: {e}") from None
    L = sk.layout
    dyn = _Dynamics(sk)
    T = trial.num_frames
    base = np.concatenate([L.base_w_v, L.base_v_v])
    f = np.zeros((T, 8, 3))
    res, tau = np.empty((T, 6)), np.empty((T, L.nu))
    p_low, R, o = np.empty((T, 8, 3)), np.empty((T, 8, 3, 3)), np.empty((T, 8, 3))
    for k in range(T):
        p_low[k], R[k], o[k] = dyn.spheres(ik.q[k])
    heights = p_low[..., 2]
    speed = np.linalg.norm(np.gradient(p_low[..., :2], 1.0 / trial.rate_hz, axis=0), axis=-1)
    candidates = (heights <= CONTACT_WINDOW_M) & (speed <= CONTACT_SPEED_M_S)
    for k in range(T):
        h = dyn.generalized(ik.q[k], ik.v[k], ik.vdot[k])
        f[k] = estimate_contact_forces(dyn, ik.q[k], h, p_low[k], heights[k], mu,
                                       candidates=candidates[k])
        Jf = sum((dyn.contact_jacobian(ik.q[k], i, p_low[k, i]).T @ f[k, i]
                  for i in np.flatnonzero(np.abs(f[k]).sum(axis=1) > 0)), np.zeros(L.nv))
        gen = h - Jf
        res[k], tau[k] = gen[base], gen[L.joint_v]
    m, series = _metrics(sk, t=ik.times, q=ik.q, qdot_joint=ik.v[:, L.joint_v], tau=tau, f=f,
                         p_force=p_low, heights=heights, p_WC=p_low, R=R, o=o,
                         skate_contact=(heights <= SKATE_CONTACT_M) & (speed <= SKATE_MAX_SPEED_M_S),
                         residual_w=res,
                         rate_hz=trial.rate_hz, mu=mu)
    m["grf_vs_plates"], measured = _plates_vs(trial, ik.times, series, sk.weight_n)
    if measured is not None:
        series["measured_grf"] = measured
    m["ik_marker_rmse_cm"] = float(ik.marker_rmse_m * 100)
    # without height/mass in the file the reference subject (1.75 m, 75 kg) is assumed
    m["subject_from_file"] = skeleton is None and bool(trial.height_m and trial.mass_kg)
    m["ik_converged_pct"] = float(100 * ik.converged.mean())
    series["q_raw"] = ik.q_raw
    return AuditResult(name=name, metrics=m, verdicts=_verdicts(m), series=series, kind="trial",
                       marker_names=tuple(trial.marker_names), markers=trial.p_WM,
                       rate_hz=trial.rate_hz, mass_kg=sk.mass_kg, events=tuple(trial.events))


def audit_path(path, *, mu: float = 0.8) -> AuditResult:
    """Audit a file: `.npz` (our Rollout) or `.c3d`/`.trc` (marker trial via gaitdrake.io.mocap)."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return audit_rollout(Rollout.load(path), mu=mu, name=path.name)
    if suffix in (".c3d", ".trc"):
        return audit_trial(read_trial(path), mu=mu, name=path.name)
    raise DataError(f"{path}: unsupported file type {suffix!r} (expected .npz, .c3d or .trc)")

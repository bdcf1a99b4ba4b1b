"""The 21-DoF skeleton: SDF -> subject-scaled Drake MultibodyPlant, named state layout, marker FK.

State convention (everything downstream uses it through `StateLayout`, never raw indices):
    x = [q (21), v (21)], Drake's ordering. q = [pelvis roll, pitch, yaw (rad), pelvis x, y, z (m),
    15 joint angles (rad)]; v = [pelvis angular velocity in world (rad/s), pelvis linear velocity
    in world (m/s), 15 joint rates (rad/s)]. Note q̇ ≠ v for the pelvis rotation (RPY rates are
    N(q) ω).
    u = 15 joint torques (N m), in `JOINTS` order (= actuator order).

Scaling to a subject (height H, mass M) from the 1.75 m / 75 kg reference: lengths ∝ H, masses ∝ M,
inertias ∝ M H², contact stiffness ∝ M (same static penetration), joint damping ∝ M H²,
torque limits ∝ M H (strength ∝ body size, a first-order rule; see TORQUE_LIMITS_NM).
"""
from __future__ import annotations

import functools
import logging
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np
from pydrake.geometry import AddContactMaterial, HalfSpace, ProximityProperties
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, CoulombFriction, MultibodyPlantConfig
from pydrake.multibody.tree import JacobianWrtVariable, JointIndex, RpyFloatingJoint
from pydrake.systems.framework import DiagramBuilder

from gaitdrake import resources
from gaitdrake.body import segments
from gaitdrake.io.markers import MARKERS, PELVIS_MARKERS  # noqa: F401 (part of the skeleton's API)

REFERENCE_HEIGHT_M = 1.75
REFERENCE_MASS_KG = 75.0
GRAVITY = 9.81  # m/s², Drake's default magnitude
SDF_PATH = resources.path("skeleton.sdf")

BASE_JOINT = "pelvis_free"
BASE_Q = ("pelvis_rx", "pelvis_ry", "pelvis_rz", "pelvis_x", "pelvis_y", "pelvis_z")
JOINTS = (
    "lumbar_extension", "lumbar_bending", "lumbar_rotation",
    "hip_flexion_l", "hip_adduction_l", "hip_rotation_l", "knee_flexion_l",
    "ankle_dorsiflexion_l", "subtalar_inversion_l",
    "hip_flexion_r", "hip_adduction_r", "hip_rotation_r", "knee_flexion_r",
    "ankle_dorsiflexion_r", "subtalar_inversion_r",
)
FEET = {"l": "calcn_l", "r": "calcn_r"}
FOOT_SPHERES = ("heel", "met1", "met5", "toe")

# Peak voluntary joint torques (N m) of a 75 kg, 1.75 m adult, used as symmetric bounds on the
# policy's torques. The larger of the two directions, rounded:
# hip flexion/extension 250 (Anderson et al. 2007, J Biomech 40:3105), hip ab/adduction 150 and
# rotation 80 (Cahalan et al. 1989, Clin Orthop 246:136), knee extension 250
# (Anderson et al. 2007), ankle plantarflexion 200 (Anderson et al. 2007), subtalar
# inversion/eversion 60 (Hunt et al. 2009), lumbar extension 250, lateral bending 150, axial
# rotation 80 (McGill 1992; Thorstensson & Nilsson 1982).
TORQUE_LIMITS_NM = {
    "lumbar_extension": 250.0, "lumbar_bending": 150.0, "lumbar_rotation": 80.0,
    "hip_flexion": 250.0, "hip_adduction": 150.0, "hip_rotation": 80.0,
    "knee_flexion": 250.0, "ankle_dorsiflexion": 200.0, "subtalar_inversion": 60.0,
}


@dataclass(frozen=True)
class Subject:
    """Body size of the simulated subject: height_m (m), mass_kg (kg), and optionally a
    calibrated body (see `gaitdrake.body.segments`): segment_scales ((name, factor), ...)
    relative to the height-scaled model, marker_offsets ((marker, dx, dy, dz), ...) in m in the
    marker's body frame. Empty = the height- and mass-scaled model."""

    height_m: float = REFERENCE_HEIGHT_M
    mass_kg: float = REFERENCE_MASS_KG
    segment_scales: tuple[tuple[str, float], ...] = ()
    marker_offsets: tuple[tuple[str, float, float, float], ...] = ()

    def __post_init__(self):
        if not (0.5 <= self.height_m <= 2.5):
            raise ValueError(f"subject height {self.height_m} m is outside 0.5-2.5 m")
        if not (10.0 <= self.mass_kg <= 250.0):
            raise ValueError(f"subject mass {self.mass_kg} kg is outside 10-250 kg")
        segments.check(dict(self.segment_scales),
                       {m[0]: tuple(m[1:]) for m in self.marker_offsets}, MARKERS)

    @property
    def length_scale(self) -> float:
        return self.height_m / REFERENCE_HEIGHT_M

    @property
    def mass_scale(self) -> float:
        return self.mass_kg / REFERENCE_MASS_KG


def subject_of(trial) -> Subject:
    """The subject of a Trial: its height and mass where known, the reference's otherwise."""
    return Subject(height_m=trial.height_m or REFERENCE_HEIGHT_M,
                   mass_kg=trial.mass_kg or REFERENCE_MASS_KG)


def scaled_sdf(subject: Subject) -> str:
    """The SDF text of models/skeleton.sdf scaled to `subject` (see module docstring)."""
    kl, km = subject.length_scale, subject.mass_scale
    ET.register_namespace("drake", "http://drake.mit.edu")  # Drake's parser wants the prefix
    root = ET.fromstring(SDF_PATH.read_text())
    drake_ns = "{http://drake.mit.edu}"

    def scale_text(el, k, count=None):
        vals = [float(v) for v in el.text.split()]
        n = len(vals) if count is None else count
        el.text = " ".join(repr(v * k) if i < n else repr(v) for i, v in enumerate(vals))

    for pose in root.iter("pose"):
        scale_text(pose, kl, count=3)  # translation only; the rpy part is an angle
    for tag in ("radius", "length", "size"):
        for el in root.iter(tag):
            scale_text(el, kl)
    for el in root.iter("mass"):
        scale_text(el, km)
    for inertia in root.iter("inertia"):
        for el in inertia:
            scale_text(el, km * kl**2)
    for el in root.iter("damping"):
        scale_text(el, km * kl**2)
    for el in root.iter(f"{drake_ns}point_contact_stiffness"):
        scale_text(el, km)
    if subject.segment_scales or subject.marker_offsets:
        segments.apply(root, dict(subject.segment_scales),
                       {m[0]: tuple(m[1:]) for m in subject.marker_offsets})
    return ET.tostring(root, encoding="unicode")


@dataclass(frozen=True)
class StateLayout:
    """Named views into q [21], v [21], x = [q, v] [42] and u [15]."""

    q_names: tuple[str, ...]
    v_names: tuple[str, ...]
    joint_q: np.ndarray  # [15] q index of each of JOINTS
    joint_v: np.ndarray  # [15] v index of each of JOINTS
    base_rpy_q: np.ndarray  # [3] roll, pitch, yaw (rad)
    base_xyz_q: np.ndarray  # [3] pelvis origin in world (m)
    base_w_v: np.ndarray  # [3] pelvis angular velocity in world (rad/s)
    base_v_v: np.ndarray  # [3] pelvis linear velocity in world (m/s)

    @property
    def nq(self) -> int:
        return len(self.q_names)

    @property
    def nv(self) -> int:
        return len(self.v_names)

    @property
    def nx(self) -> int:
        return self.nq + self.nv

    @property
    def nu(self) -> int:
        return len(self.joint_q)

    def q_index(self, name: str) -> int:
        """Index in q of a joint (`JOINTS` name) or a base coordinate (`BASE_Q` name)."""
        return _index(name, self.base_rpy_q, self.base_xyz_q, self.joint_q)

    def v_index(self, name: str) -> int:
        """Index in v of a joint's rate; base names map to ω (for r*) or linear velocity."""
        return _index(name, self.base_w_v, self.base_v_v, self.joint_v)


def _index(name: str, base_angular, base_linear, joints) -> int:
    """The entry of `name` (BASE_Q or JOINTS) among a state half's index arrays."""
    if name in BASE_Q:
        i = BASE_Q.index(name)
        return int(base_angular[i] if i < 3 else base_linear[i - 3])
    if name in JOINTS:
        return int(joints[JOINTS.index(name)])
    raise KeyError(f"unknown coordinate {name!r}; known: {BASE_Q + JOINTS}")


def add_skeleton(plant, subject: Subject, *, ground: bool = True):
    """Add the scaled skeleton, its RPY floating base, actuators and the ground to `plant`.

    Call before `plant.Finalize()`. Returns the model instance. Actuators are added in `JOINTS`
    order with infinite effort limits: the policy bounds its torques itself (tanh), so the
    plant never clips and gradients stay exact.
    """
    parser = Parser(plant)
    (model,) = parser.AddModelsFromString(scaled_sdf(subject), "sdf")
    pelvis = plant.GetBodyByName("pelvis", model)
    plant.AddJoint(RpyFloatingJoint(BASE_JOINT, plant.world_frame(), pelvis.body_frame()))
    for name in JOINTS:
        plant.AddJointActuator(name, plant.GetJointByName(name, model))
    if ground:
        props = ProximityProperties()
        # The ground is rigid in SAP's point-contact model: the foot spheres carry the compliance.
        AddContactMaterial(friction=CoulombFriction(0.8, 0.8), properties=props)
        props.AddProperty("material", "point_contact_stiffness", 1e8)
        props.AddProperty("material", "relaxation_time", 0.0)
        plant.RegisterCollisionGeometry(plant.world_body(), RigidTransform(), HalfSpace(),
                                        "ground", props)
    return model


def make_layout(plant) -> StateLayout:
    """Build the named layout of a finalized plant holding one skeleton."""
    base = plant.GetJointByName(BASE_JOINT)
    q0, v0 = base.position_start(), base.velocity_start()
    joints = [plant.GetJointByName(n) for n in JOINTS]
    return StateLayout(
        q_names=tuple(plant.GetPositionNames(add_model_instance_prefix=False)),
        v_names=tuple(plant.GetVelocityNames(add_model_instance_prefix=False)),
        joint_q=np.array([j.position_start() for j in joints]),
        joint_v=np.array([j.velocity_start() for j in joints]),
        base_rpy_q=np.arange(q0, q0 + 3), base_xyz_q=np.arange(q0 + 3, q0 + 6),
        base_w_v=np.arange(v0, v0 + 3), base_v_v=np.arange(v0 + 3, v0 + 6),
    )


@dataclass(frozen=True)
class Skeleton:
    """A finalized double plant (with its diagram, from build_diagram) for one subject, plus
    what the model knows.

    plant: MultibodyPlant[float] (discrete, SAP, time step `dt` in s).
    joint_lower/upper: [15] position limits (rad), JOINTS order. torque_limit: [15] (N m).
    """

    subject: Subject
    dt: float
    diagram: object
    plant: object
    scene_graph: object
    layout: StateLayout
    joint_lower: np.ndarray
    joint_upper: np.ndarray
    torque_limit: np.ndarray
    marker_frames: tuple
    foot_spheres: tuple  # [8] FootSphere, FEET x FOOT_SPHERES order
    gravity_m_s2: float = GRAVITY  # the plant's gravity (m/s², along −z)

    @property
    def mass_kg(self) -> float:
        return self.subject.mass_kg

    @property
    def weight_n(self) -> float:
        """Body weight under standard gravity (N), the unit of ground reaction forces in BW."""
        return self.subject.mass_kg * GRAVITY

    def standing_q(self, lean_deg: float = 2.0) -> np.ndarray:
        """q [21]: upright reference pose on flat ground.

        Every joint at 0 except the ankles, dorsiflexed by `lean_deg` so that the whole body
        leans forward as in quiet stance (centre of mass ~3 cm ahead of the ankles). The pelvis
        is placed so that the ankles' midpoint is above the world origin and the soles are
        lowered by the static penetration of 8 spheres sharing body weight equally.
        """
        L = self.layout
        q = np.zeros(L.nq)
        lean = math.radians(lean_deg)
        q[L.q_index("ankle_dorsiflexion_l")] = q[L.q_index("ankle_dorsiflexion_r")] = lean
        q[L.base_rpy_q[1]] = lean  # positive pitch about +y tips the body forward
        plant = self.plant
        ctx = plant.CreateDefaultContext()
        plant.SetPositions(ctx, q)
        lowest = min(plant.EvalBodyPoseInWorld(ctx, plant.get_body(s.body_index)).multiply(s.p_BS)[2]
                     - s.radius for s in self.foot_spheres)
        ankles = [plant.EvalBodyPoseInWorld(ctx, plant.GetBodyByName(b)).translation()
                  for b in FEET.values()]
        mid = 0.5 * (ankles[0] + ankles[1])
        k = 1.0e6 * self.subject.mass_scale  # N/m per sphere (models/build_skeleton.py)
        penetration = self.weight_n / (8 * k)
        q[L.base_xyz_q] -= np.array([mid[0], mid[1], lowest + penetration])
        return q

    def q_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) [21] position bounds of all of q (rad, m): the joint limits, and
        ±inf for the free floating base."""
        lo, hi = np.full(self.layout.nq, -np.inf), np.full(self.layout.nq, np.inf)
        lo[self.layout.joint_q], hi[self.layout.joint_q] = self.joint_lower, self.joint_upper
        return lo, hi

    def damping_v(self) -> np.ndarray:
        """[21] viscous damping of each generalized velocity (N m s/rad or N s/m) from the SDF's
        joint dynamics (the plant applies it implicitly); 0 for the floating base."""
        d = np.zeros(self.layout.nv)
        for i in range(self.plant.num_joints()):
            j = self.plant.get_joint(JointIndex(i))
            if j.num_velocities() > 0:
                d[j.velocity_start():j.velocity_start() + j.num_velocities()] = j.default_damping_vector()
        return d

    def standing_x(self) -> np.ndarray:
        """x [42]: the standing pose at rest."""
        return np.concatenate([self.standing_q(), np.zeros(self.layout.nv)])


def build_diagram(dt: float, add_models, *, gravity_m_s2: float = GRAVITY,
                  generalized_force_input: bool = False):
    """The one builder of the simulated diagram: a discrete MultibodyPlant (time step dt in s,
    SAP, point contact) and its SceneGraph, populated by add_models(plant) (e.g. add_skeleton),
    gravity_m_s2 (m/s²) along −z, finalized, with the actuation exported as input port 0
    (and, with generalized_force_input, the applied generalized force as port 1, for models
    whose joints have no JointActuator). Returns (diagram, plant, scene_graph)."""
    builder = DiagramBuilder()
    config = MultibodyPlantConfig(time_step=dt, discrete_contact_approximation="sap",
                                  contact_model="point", use_sampled_output_ports=False)
    plant, scene_graph = AddMultibodyPlant(config, builder)
    add_models(plant)
    plant.mutable_gravity_field().set_gravity_vector([0.0, 0.0, -gravity_m_s2])
    plant.Finalize()
    builder.ExportInput(plant.get_actuation_input_port(), "actuation")
    if generalized_force_input:
        builder.ExportInput(plant.get_applied_generalized_force_input_port(), "tau")
    return builder.Build(), plant, scene_graph


def load(subject: Subject = Subject(), dt: float = 0.005, gravity_m_s2: float = GRAVITY) -> Skeleton:
    """Build (and cache) the double-precision skeleton plant for `subject` with time step dt (s)
    and gravity of gravity_m_s2 (m/s², along −z; tests of conservation laws set 0)."""
    return _load(subject, float(dt), float(gravity_m_s2))


@functools.lru_cache(maxsize=8)
def _load(subject: Subject, dt: float, gravity_m_s2: float) -> Skeleton:
    if not (1e-4 <= dt <= 0.05):
        raise ValueError(f"time step dt={dt} s is outside 1e-4..0.05 s")
    # Drake warns once per plant that a rigid half space takes no part in deformable contact;
    # there is no deformable body here, so that line is noise for our users.
    logging.getLogger("drake").setLevel(logging.ERROR)
    diagram, plant, scene_graph = build_diagram(dt, lambda p: add_skeleton(p, subject),
                                                gravity_m_s2=gravity_m_s2)
    joints = [plant.GetJointByName(n) for n in JOINTS]
    generic = [n.rsplit("_", 1)[0] if n.endswith(("_l", "_r")) else n for n in JOINTS]
    torque = np.array([TORQUE_LIMITS_NM[g] for g in generic]) * subject.mass_scale * subject.length_scale
    return Skeleton(
        subject=subject, dt=dt, diagram=diagram, plant=plant, scene_graph=scene_graph,
        layout=make_layout(plant),
        joint_lower=np.array([j.position_lower_limits()[0] for j in joints]),
        joint_upper=np.array([j.position_upper_limits()[0] for j in joints]),
        torque_limit=torque, marker_frames=tuple(plant.GetFrameByName(m) for m in MARKERS),
        foot_spheres=find_foot_spheres(plant, scene_graph), gravity_m_s2=gravity_m_s2,
    )


@dataclass(frozen=True)
class FootSphere:
    """A contact sphere: `name` = "{side}_{FOOT_SPHERES item}", p_BS [3] (m) in its body's frame."""

    name: str
    side: str
    body_index: object
    p_BS: np.ndarray
    radius: float
    geometry_id: object


def find_foot_spheres(plant, scene_graph) -> tuple[FootSphere, ...]:
    """The [8] foot contact spheres of a finalized skeleton plant, FEET x FOOT_SPHERES order
    (geometry ids are those of this plant's scene graph)."""
    inspector = scene_graph.model_inspector()
    out = []
    for side, body_name in FEET.items():
        body = plant.GetBodyByName(body_name)
        for gid in plant.GetCollisionGeometriesForBody(body):
            name = inspector.GetName(gid).split("::")[-1]
            out.append(FootSphere(name=f"{side}_{name}", side=side, body_index=body.index(),
                                  p_BS=inspector.GetPoseInFrame(gid).translation().copy(),
                                  radius=float(inspector.GetShape(gid).radius()),
                                  geometry_id=gid))
    order = {f"{s}_{n}": i for i, (s, n) in enumerate((s, n) for s in FEET for n in FOOT_SPHERES)}
    return tuple(sorted(out, key=lambda f: order[f.name]))


class MarkerKinematics:
    """Marker forward kinematics in double with the exact analytic Jacobian w.r.t. q.

    One plant context, reused; not thread-safe (one instance per worker).
    """

    def __init__(self, skeleton: Skeleton):
        self.skeleton = skeleton
        self.plant = skeleton.plant
        self.context = self.plant.CreateDefaultContext()
        self.frames = skeleton.marker_frames
        self._zero = np.zeros(3)

    def positions(self, q: np.ndarray, com: bool = False) -> np.ndarray:
        """q: [21] -> p_WM: [M, 3] marker positions in world (m); with com, the whole-body
        centre of mass p_WCcm as an extra last row ([M + 1, 3])."""
        self.plant.SetPositions(self.context, q)
        rows = [f.CalcPoseInWorld(self.context).translation() for f in self.frames]
        if com:
            rows.append(self.plant.CalcCenterOfMassPositionInWorld(self.context))
        return np.stack(rows)

    def positions_and_jacobian(self, q: np.ndarray, com: bool = False
                               ) -> tuple[np.ndarray, np.ndarray]:
        """q: [21] -> (p_WM [M, 3] (m), dp_WM/dq [M, 3, 21] (m/rad or m/m)); with com, the
        centre of mass and its Jacobian as an extra last row (M + 1 rows).

        The Jacobian is w.r.t. q̇ (JacobianWrtVariable.kQDot), which is ∂p/∂q exactly.
        """
        self.plant.SetPositions(self.context, q)
        world = self.plant.world_frame()
        n = len(self.frames) + int(com)
        p = np.empty((n, 3))
        J = np.empty((n, 3, self.plant.num_positions()))
        for i, f in enumerate(self.frames):
            p[i] = f.CalcPoseInWorld(self.context).translation()
            J[i] = self.plant.CalcJacobianTranslationalVelocity(
                self.context, JacobianWrtVariable.kQDot, f, self._zero, world, world)
        if com:
            p[-1] = self.plant.CalcCenterOfMassPositionInWorld(self.context)
            J[-1] = self.plant.CalcJacobianCenterOfMassTranslationalVelocity(
                self.context, JacobianWrtVariable.kQDot, world, world)
        return p, J


def center_of_mass(skeleton: Skeleton, q: np.ndarray) -> np.ndarray:
    """q: [21] or [T, 21] -> p_WCom [3] or [T, 3] (m), one plant context for the whole batch."""
    plant = skeleton.plant
    ctx = plant.CreateDefaultContext()
    qs = np.atleast_2d(q)
    com = np.empty((qs.shape[0], 3))
    for k, qk in enumerate(qs):
        plant.SetPositions(ctx, qk)
        com[k] = plant.CalcCenterOfMassPositionInWorld(ctx)
    return com if np.ndim(q) == 2 else com[0]


def info(subject: Subject) -> dict:
    """Summary of the model for `gaitdrake model info`."""
    sk = load(subject)
    plant = sk.plant
    ctx = plant.CreateDefaultContext()
    q = sk.standing_q()
    return {
        "nq": plant.num_positions(), "nv": plant.num_velocities(), "na": plant.num_actuators(),
        "num_bodies": plant.num_bodies() - 1,  # without the world
        "mass_kg": float(plant.CalcTotalMass(ctx)), "height_m": subject.height_m,
        "standing_com_height_m": float(center_of_mass(sk, q)[2]),
        "dt_s": sk.dt,
        "markers": list(MARKERS),
        "joints": [
            {"name": n, "lower_deg": math.degrees(lo), "upper_deg": math.degrees(hi),
             "torque_limit_nm": float(t)}
            for n, lo, hi, t in zip(JOINTS, sk.joint_lower, sk.joint_upper, sk.torque_limit)
        ],
        "base": list(BASE_Q),
    }

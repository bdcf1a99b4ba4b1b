"""Revolute chains (the shipped model, 16 bodies) vs multi-DoF joints (ball/universal, 8 bodies).

Builds both from the same scaled skeleton (same spatial inertias, same contact spheres), times
the double and the AutoDiffXd (fully seeded) discrete SAP step side by side in one run, and
records how each variant enforces joint limits.

Run: python benchmarks/joint_variants.py [--repeats N] --json OUT
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pydrake.autodiffutils import InitializeAutoDiff  # noqa: E402
from pydrake.geometry import AddContactMaterial, HalfSpace, ProximityProperties, Sphere  # noqa: E402
from pydrake.math import RigidTransform  # noqa: E402
from pydrake.multibody.plant import CoulombFriction  # noqa: E402
from pydrake.multibody.tree import (BallRpyJoint, FixedOffsetFrame, RevoluteJoint,  # noqa: E402
                                    RpyFloatingJoint, UniversalJoint)

from gaitdrake.body.skeleton import build_diagram, load  # noqa: E402


def build_revolute():
    sk = load()
    return sk.diagram, sk.plant


def build_multidof():
    """Same bodies merged: pelvis, torso, femur, tibia, foot (talus+calcn) per side = 8 bodies.

    Lumbar and hips are BallRpyJoints, knees revolute, ankle+subtalar a UniversalJoint (their
    axes differ from the revolute model's oblique subtalar axis; timing is what is compared).
    Built by the skeleton's own diagram builder (same plant configuration); the multi-DoF
    joints take no JointActuator, so their torques enter as applied generalized force.
    """
    def add_models(plant):
        bodies = _merged_bodies(plant)
        _add_joints(plant, bodies)
        _add_contact_geometry(plant, bodies)

    diagram, plant, _ = build_diagram(0.005, add_models, generalized_force_input=True)
    return diagram, plant


def _merged_bodies(plant) -> dict:
    """name -> (body, X_WB at the reference's default pose), with the revolute model's spatial
    inertias (talus merged into calcn as the foot)."""
    ref = load().plant
    ctx = ref.CreateDefaultContext()

    def clone(name, merge=()):
        b = ref.GetBodyByName(name)
        X_WB = ref.EvalBodyPoseInWorld(ctx, b)
        M = b.CalcSpatialInertiaInBodyFrame(ctx)
        for other in merge:  # re-express the merged body's inertia in this body's frame
            o = ref.GetBodyByName(other)
            X_BO = X_WB.inverse().multiply(ref.EvalBodyPoseInWorld(ctx, o))
            M_O = o.CalcSpatialInertiaInBodyFrame(ctx)
            M += M_O.ReExpress(X_BO.rotation()).Shift(-X_BO.translation())
        body = plant.AddRigidBody(name, M)
        return body, X_WB

    bodies = {n: clone(n) for n in ("pelvis", "torso", "femur_l", "femur_r", "tibia_l",
                                    "tibia_r")}
    for s in "lr":
        bodies[f"foot_{s}"] = clone(f"calcn_{s}", merge=(f"talus_{s}",))
    return bodies


def _add_joints(plant, bodies: dict) -> None:
    def frames(parent, child):
        pb, X_WP = bodies[parent]
        cb, X_WC = bodies[child]
        X_PC = X_WP.inverse().multiply(X_WC)
        F = plant.AddFrame(FixedOffsetFrame(f"{child}_parent", pb.body_frame(), X_PC))
        return F, cb.body_frame()

    plant.AddJoint(RpyFloatingJoint("pelvis_free", plant.world_frame(),
                                    bodies["pelvis"][0].body_frame()))
    plant.AddJoint(BallRpyJoint("lumbar", *frames("pelvis", "torso")))
    for s in "lr":
        plant.AddJoint(BallRpyJoint(f"hip_{s}", *frames("pelvis", f"femur_{s}")))
        knee = plant.AddJoint(RevoluteJoint(f"knee_{s}", *frames(f"femur_{s}", f"tibia_{s}"),
                                            np.array([0.0, 1.0, 0.0]), 10.0))
        plant.AddJointActuator(f"knee_{s}", knee)
        plant.AddJoint(UniversalJoint(f"ankle_{s}", *frames(f"tibia_{s}", f"foot_{s}"),
                                      10.0))


def _add_contact_geometry(plant, bodies: dict) -> None:
    props = ProximityProperties()
    AddContactMaterial(friction=CoulombFriction(0.8, 0.8), properties=props)
    props.AddProperty("material", "point_contact_stiffness", 1e6)
    props.AddProperty("material", "relaxation_time", 0.005)
    for sphere in load().foot_spheres:
        body = bodies[f"foot_{sphere.side}"][0]
        # the foot frame is calcn's frame, so the sphere poses carry over unchanged
        plant.RegisterCollisionGeometry(body, RigidTransform(sphere.p_BS), Sphere(sphere.radius),
                                        sphere.name, props)
    ground = ProximityProperties()
    AddContactMaterial(friction=CoulombFriction(0.8, 0.8), properties=ground)
    ground.AddProperty("material", "point_contact_stiffness", 1e8)
    ground.AddProperty("material", "relaxation_time", 0.0)
    plant.RegisterCollisionGeometry(plant.world_body(), RigidTransform(), HalfSpace(), "ground",
                                    ground)


def _standing_x(plant):
    sk = load()
    x = np.zeros(plant.num_positions() + plant.num_velocities())
    base = plant.GetJointByName("pelvis_free")
    x[base.position_start() + 5] = sk.standing_q()[sk.layout.base_xyz_q[2]]
    return x


def time_steps(diagram, plant, repeats: int) -> dict:
    ctx = diagram.CreateDefaultContext()
    pctx = plant.GetMyContextFromRoot(ctx)
    x0 = _standing_x(plant)
    plant.SetPositionsAndVelocities(pctx, x0)
    for i in range(diagram.num_input_ports()):
        diagram.get_input_port(i).FixValue(ctx, np.zeros(diagram.get_input_port(i).size()))
    t0 = time.perf_counter()
    for _ in range(repeats):
        ctx.SetDiscreteState(x0)
        diagram.EvalUniquePeriodicDiscreteUpdate(ctx)
    double_ms = (time.perf_counter() - t0) / repeats * 1e3

    ad = diagram.ToAutoDiffXd()
    actx = ad.CreateDefaultContext()
    nu = [ad.get_input_port(i).size() for i in range(ad.num_input_ports())]
    seeds = InitializeAutoDiff(np.concatenate([x0] + [np.zeros(n) for n in nu]))[:, 0]
    n_ad = max(1, repeats // 10)
    t0 = time.perf_counter()
    for _ in range(n_ad):
        actx.SetDiscreteState(seeds[:len(x0)])
        off = len(x0)
        for i, n in enumerate(nu):
            ad.get_input_port(i).FixValue(actx, seeds[off:off + n])
            off += n
        ad.EvalUniquePeriodicDiscreteUpdate(actx)
    autodiff_ms = (time.perf_counter() - t0) / n_ad * 1e3
    return {"bodies": plant.num_bodies() - 1, "nq": plant.num_positions(),
            "double_step_ms": double_ms, "autodiff_full_seed_step_ms": autodiff_ms}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    rev = time_steps(*build_revolute(), args.repeats)
    multi = time_steps(*build_multidof(), args.repeats)
    out = {
        "revolute_chains": rev | {
            "joint_limits": "enforced by SAP as constraints on every 1-DoF joint",
            "actuators": "JointActuator per joint (15)"},
        "ball_universal": multi | {
            "joint_limits": "none: SAP rejects finite limits on multi-DoF joints; SDF parser "
                            "ignores <limit> on ball/universal",
            "actuators": "only the knees; others via applied generalized force"},
        "double_speedup_multidof": rev["double_step_ms"] / multi["double_step_ms"],
        "autodiff_speedup_multidof": rev["autodiff_full_seed_step_ms"]
        / multi["autodiff_full_seed_step_ms"],
        "choice": "revolute_chains",
    }
    print(json.dumps(out, indent=2))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The 21-DoF model: structure, anthropometry, scaling, marker FK and its Jacobian, standing."""
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gaitdrake.body import skeleton as S
from gaitdrake.cli.demo import simulate_hold

ROOT = Path(__file__).resolve().parent.parent


def test_generator_reproduces_committed_sdf():
    sys.path.insert(0, str(ROOT / "models"))
    try:
        import build_skeleton
    finally:
        sys.path.pop(0)
    assert build_skeleton.build() == (ROOT / "models" / "skeleton.sdf").read_text()


def test_structure(skeleton):
    p = skeleton.plant
    assert (p.num_positions(), p.num_velocities(), p.num_actuators()) == (21, 21, 15)
    assert skeleton.layout.nx == 42 and skeleton.layout.nu == 15
    assert math.isclose(p.CalcTotalMass(p.CreateDefaultContext()), 75.0, rel_tol=1e-12)
    # actuator k drives joint JOINTS[k]
    for k, name in enumerate(S.JOINTS):
        assert p.get_joint_actuator(p.GetJointActuatorByName(name).index()).index() == k
    assert len(skeleton.foot_spheres) == 8
    assert np.all(skeleton.joint_lower < 0) and np.all(skeleton.joint_upper > 0)
    assert np.all(skeleton.torque_limit > 0)


def test_layout_names_match_drake(skeleton):
    L = skeleton.layout
    for name in S.JOINTS:
        assert L.q_names[L.q_index(name)] == f"{name}_q"
        assert L.v_names[L.v_index(name)] == f"{name}_w"
    assert L.q_names[L.q_index("pelvis_z")] == "pelvis_free_z"
    with pytest.raises(KeyError):
        L.q_index("elbow")


def test_standing_com_height_and_feet_on_ground(skeleton):
    q = skeleton.standing_q()
    com = S.center_of_mass(skeleton, q)
    assert 0.53 <= com[2] / 1.75 <= 0.58
    # quiet-stance lean: COM ahead of the ankles, inside the support polygon
    fk = S.MarkerKinematics(skeleton)
    p = dict(zip(S.MARKERS, fk.positions(q)))
    assert p["LANK"][0] < com[0] < p["LTOE"][0]
    plant = skeleton.plant
    ctx = plant.CreateDefaultContext()
    plant.SetPositions(ctx, q)
    lows = [plant.EvalBodyPoseInWorld(ctx, plant.get_body(s.body_index)).multiply(s.p_BS)[2]
            - s.radius for s in skeleton.foot_spheres]
    assert max(lows) < 0 and min(lows) > -1e-3  # every sphere touches, by under 1 mm


def test_scaling_to_small_subject(skeleton):
    small = S.load(S.Subject(height_m=1.60, mass_kg=55.0))
    p = small.plant
    assert math.isclose(p.CalcTotalMass(p.CreateDefaultContext()), 55.0, rel_tol=1e-12)
    ref = S.MarkerKinematics(skeleton).positions(np.zeros(21))
    sm = S.MarkerKinematics(small).positions(np.zeros(21))
    spread = lambda m: m - m.mean(axis=0)  # noqa: E731
    np.testing.assert_allclose(spread(sm), spread(ref) * 1.60 / 1.75, atol=1e-12)
    np.testing.assert_allclose(small.torque_limit,
                               skeleton.torque_limit * (55 / 75) * (1.60 / 1.75), rtol=1e-12)
    com = S.center_of_mass(small, small.standing_q())
    assert 0.53 <= com[2] / 1.60 <= 0.58


def test_marker_fk_equals_drake_points_positions(skeleton):
    rng = np.random.default_rng(0)
    fk = S.MarkerKinematics(skeleton)
    plant = skeleton.plant
    ctx = plant.CreateDefaultContext()
    for _ in range(3):
        q = skeleton.standing_q() + rng.normal(scale=0.3, size=21)
        plant.SetPositions(ctx, q)
        ref = np.stack([plant.CalcPointsPositions(ctx, f, np.zeros(3), plant.world_frame())[:, 0]
                        for f in skeleton.marker_frames])
        np.testing.assert_allclose(fk.positions(q), ref, atol=1e-14)


def test_marker_jacobian_matches_central_differences(skeleton):
    rng = np.random.default_rng(1)
    fk = S.MarkerKinematics(skeleton)
    q = skeleton.standing_q() + rng.normal(scale=0.3, size=21)
    _, J = fk.positions_and_jacobian(q)
    h = 1e-6
    J_fd = np.empty_like(J)
    for i in range(21):
        dq = np.zeros(21)
        dq[i] = h
        J_fd[:, :, i] = (fk.positions(q + dq) - fk.positions(q - dq)) / (2 * h)
    np.testing.assert_allclose(J, J_fd, atol=1e-8)


def test_standing_pose_held_by_joint_pd_for_two_seconds(skeleton):
    run = simulate_hold(skeleton, 2.0, kp=3000.0)
    L = skeleton.layout
    x = run["x"]
    drift = np.linalg.norm(x[-1, L.base_xyz_q] - x[0, L.base_xyz_q])
    assert drift < 0.01
    settled = run["fz"][-100:]  # the last 0.5 s
    assert np.all(settled > 0)  # feet in contact throughout
    assert abs(settled.mean() / skeleton.weight_n - 1) < 0.02


def test_passive_model_collapses(skeleton):
    run = simulate_hold(skeleton, 1.5, kp=0.0)
    z = skeleton.layout.base_xyz_q[2]
    assert run["x"][0, z] - run["x"][-1, z] > 0.2  # without torques the body folds


def test_model_info_cli_json():
    out = subprocess.run([sys.executable, "-m", "gaitdrake.cli.main", "model", "info", "--height",
                          "1.6", "--mass", "55", "--json"], capture_output=True, text=True,
                         check=True)
    d = json.loads(out.stdout)
    assert (d["nq"], d["nv"], d["na"]) == (21, 21, 15)
    assert math.isclose(d["mass_kg"], 55.0, rel_tol=1e-9) and d["height_m"] == 1.6
    assert d["markers"] == list(S.MARKERS)
    assert [j["name"] for j in d["joints"]] == list(S.JOINTS)


def test_model_info_cli_rejects_bad_subject():
    out = subprocess.run([sys.executable, "-m", "gaitdrake.cli.main", "model", "info", "--height",
                          "7"], capture_output=True, text=True)
    assert out.returncode == 2
    assert "height" in out.stderr and "Traceback" not in out.stderr

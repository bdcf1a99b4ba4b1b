"""Physics audit against known truths: our own Drake rollouts (residual ≈ 0), injected faults of
known size (penetration, floating, skating, an unrecorded push, friction, joint limits), force
plates of known error, the report and OpenSim exports, and bad inputs through the CLI."""
import json

import numpy as np
import pytest
from pydrake.multibody.math import SpatialForce
from pydrake.multibody.plant import ExternallyAppliedSpatialForce

import gaitdrake.audit.report as rep
from gaitdrake.audit.core import audit_path, audit_rollout, audit_trial
from gaitdrake.audit.export import read_mot, write_trc
from gaitdrake.audit.report import NORMATIVE_PATH, write_report
from gaitdrake.body.skeleton import MARKERS, MarkerKinematics
from gaitdrake.cli.main import main
from gaitdrake.errors import DataError
from gaitdrake.io.records import ForcePlates, GaitEvent, Rollout, Trial
from gaitdrake.physics.bridge import Physics


def simulate(sk, steps, q_ref, *, kp=3000.0, push_n=None):
    """Rollout from standing under joint PD toward q_ref(t) [15]; push_n [3] N on the pelvis
    (applied in the simulation, not recorded). Contact forces are read before each step, so
    contact_force[k] is the force of the step k -> k+1 (the Rollout contract)."""
    plant, diagram, L = sk.plant, sk.diagram, sk.layout
    ctx = diagram.CreateDefaultContext()
    pctx = plant.GetMyContextFromRoot(ctx)
    x0 = sk.standing_x()
    plant.SetPositionsAndVelocities(pctx, x0)
    if push_n is not None:
        f = ExternallyAppliedSpatialForce()
        f.body_index = plant.GetBodyByName("pelvis").index()
        f.p_BoBq_B = np.zeros(3)
        f.F_Bq_W = SpatialForce(np.zeros(3), np.asarray(push_n, float))
        plant.get_applied_spatial_force_input_port().FixValue(pctx, [f])
    sphere = {s.geometry_id: i for i, s in enumerate(sk.foot_spheres)}
    xs, us, cfs, cps = [x0], [], [], []
    for k in range(steps):
        u = kp * (q_ref(k * sk.dt) - xs[-1][L.joint_q])
        diagram.get_input_port(0).FixValue(ctx, u)
        cr = plant.get_contact_results_output_port().Eval(pctx)
        cf, cp = np.zeros((8, 3)), np.full((8, 3), np.nan)
        for i in range(cr.num_point_pair_contacts()):
            c = cr.point_pair_contact_info(i)
            pair = c.point_pair()
            # contact_force() acts on body B: negate it when the sphere is geometry A
            j, sign = (sphere[pair.id_A], -1.0) if pair.id_A in sphere else (sphere[pair.id_B], 1.0)
            cf[j] += sign * c.contact_force()
            cp[j] = c.contact_point()
        ctx.SetDiscreteState(diagram.EvalUniquePeriodicDiscreteUpdate(ctx).get_vector().value())
        xs.append(plant.GetPositionsAndVelocities(pctx).copy())
        us.append(u)
        cfs.append(cf)
        cps.append(cp)
    x = np.array(xs)
    kin = MarkerKinematics(sk)
    markers = np.stack([kin.positions(xx[:L.nq]) for xx in x])
    return Rollout(x=x, u=np.array(us), contact_force=np.array(cfs), contact_point=np.array(cps),
                   markers=markers, dt=sk.dt, height_m=sk.subject.height_m, mass_kg=sk.mass_kg,
                   marker_names=MARKERS)


def squat_ref(sk):
    L = sk.layout
    q0 = sk.standing_q()[L.joint_q]
    gain = {"hip_flexion": 1.0, "knee_flexion": 2.0, "ankle_dorsiflexion": 1.0}
    col = {f"{j}_{s}": list(L.joint_q).index(L.q_index(f"{j}_{s}")) for j in gain for s in "lr"}

    def ref(t):
        q = q0.copy()
        a = 0.15 * (1 - np.cos(2 * np.pi * 2.0 * t))  # up to 0.3 rad hip flexion in 0.25 s
        for name, c in col.items():
            q[c] += gain[name.rsplit("_", 1)[0]] * a
        return q
    return ref


@pytest.fixture(scope="module")
def standing(skeleton):
    q0 = skeleton.standing_q()[skeleton.layout.joint_q]
    return simulate(skeleton, 30, lambda t: q0)


@pytest.fixture(scope="module")
def squat(skeleton):
    return simulate(skeleton, 40, squat_ref(skeleton))


def marker_trial(sk, qs, rate=100.0, **kw):
    kin = MarkerKinematics(sk)
    p = np.stack([kin.positions(q) for q in qs])
    return Trial(marker_names=MARKERS, p_WM=p, mask=np.ones(p.shape[:2], bool), rate_hz=rate,
                 height_m=sk.subject.height_m, mass_kg=sk.mass_kg, source="synthetic.c3d", **kw)


def still(sk, T=30):
    return np.tile(sk.standing_q(), (T, 1))


def test_standing_rollout_has_near_zero_residual(standing):
    r = audit_rollout(standing, name="standing")
    m = r.metrics
    assert m["residual_force_peak_n"] < 1e-3 and m["residual_moment_peak_nm"] < 1e-3
    # the joint torques recovered from the actuated rows are the commanded ones
    assert m["torque_vs_commanded_max_nm"] < 1e-3
    assert 0.9 < m["peak_vgrf_bw"] < 1.2
    assert m["penetration_max_mm"] < 1.0 and m["friction_cone_violation"] == 0.0
    assert r.verdicts["overall"] == "pass", r.verdicts
    assert m["grf_vs_plates"] is None and m["ik_marker_rmse_cm"] is None


def test_moving_rollout_has_near_zero_residual(squat, skeleton):
    L = skeleton.layout
    assert np.ptp(squat.x[:, L.base_xyz_q[2]]) > 0.02  # the pelvis really moves (> 2 cm)
    m = audit_rollout(squat).metrics
    assert m["residual_force_peak_n"] < 0.01 and m["residual_moment_peak_nm"] < 0.01
    assert m["torque_vs_commanded_max_nm"] < 0.01


def test_bridge_rollout_has_near_zero_residual(skeleton):
    """Rollouts recorded by gaitdrake.physics.bridge (the VAE's simulator) follow the same contract."""
    T = 30
    u = 20.0 * np.sin(0.2 * np.arange(T)[:, None] + np.arange(15)[None])  # open-loop torques (N m)
    with Physics(workers=0) as ph:
        ro = ph.simulate(skeleton.standing_x()[None], u[None])[0]
    m = audit_rollout(ro).metrics
    assert m["residual_force_peak_n"] < 1e-3 and m["residual_moment_peak_nm"] < 1e-3
    assert m["torque_vs_commanded_max_nm"] < 1e-3 and m["peak_vgrf_bw"] > 0.9


def test_unrecorded_push_shows_as_200_n_residual(skeleton):
    q0 = skeleton.standing_q()[skeleton.layout.joint_q]
    ro = simulate(skeleton, 20, lambda t: q0, push_n=[200.0, 0.0, 0.0])
    r = audit_rollout(ro)
    res = r.series["residual_force"]
    np.testing.assert_allclose(res[:, 0], 200.0, atol=0.5)
    assert np.abs(res[:, 1:]).max() < 0.5
    # applied at the pelvis origin P: about the COM C the missing moment is (p_P − p_C) × F
    s = r.series
    lever = s["q"][:, skeleton.layout.base_xyz_q] - s["com"]
    expected = np.cross(lever, np.array([200.0, 0.0, 0.0]))
    np.testing.assert_allclose(s["residual_moment"], expected, atol=0.05)
    assert np.abs(s["residual_moment_pelvis"]).max() < 0.05
    assert r.verdicts["residual_force_peak_n"] == "fail"


def test_friction_cone_violation_of_known_size(standing):
    cf = standing.contact_force.copy()
    k, i = 10, 0  # left heel, loaded in stance
    fn = cf[k, i, 2]
    cf[k, i, :2] = [1.5 * 0.8 * fn, 0.0]  # |f_t| = 1.5 μ f_n -> violation 0.5
    bad = Rollout(x=standing.x, u=standing.u, contact_force=cf, contact_point=standing.contact_point,
                  markers=standing.markers, dt=standing.dt)
    r = audit_rollout(bad, mu=0.8)
    assert r.metrics["friction_cone_violation"] == pytest.approx(0.5, abs=1e-6)
    assert r.verdicts["friction_cone_violation"] == "fail"
    assert r.metrics["ground_pull_max_n"] == 0.0
    cf[k + 1, i] = [0.0, 0.0, -50.0]  # the ground pulling the heel down with 50 N
    bad = Rollout(x=standing.x, u=standing.u, contact_force=cf, contact_point=standing.contact_point,
                  markers=standing.markers, dt=standing.dt)
    r = audit_rollout(bad, mu=0.8)
    assert r.metrics["ground_pull_max_n"] == pytest.approx(50.0)
    assert r.verdicts["ground_pull_max_n"] == "fail"


def test_joint_limit_violation_integral(standing, skeleton):
    L = skeleton.layout
    x = standing.x.copy()
    knee = L.q_index("knee_flexion_l")
    lower = skeleton.joint_lower[list(L.joint_q).index(knee)]
    x[:20, knee] = lower - np.radians(10.0)  # 10° beyond the limit for 20 steps of 5 ms
    bad = Rollout(x=x, u=standing.u, contact_force=standing.contact_force,
                  contact_point=standing.contact_point, markers=standing.markers, dt=standing.dt)
    assert audit_rollout(bad).metrics["joint_limit_violation_deg_s"] == pytest.approx(1.0, rel=1e-6)


def test_clean_marker_trial_passes(skeleton):
    r = audit_trial(marker_trial(skeleton, still(skeleton)))
    m = r.metrics
    assert m["residual_force_peak_n"] < 1.0 and m["residual_moment_peak_nm"] < 1.0
    assert m["peak_vgrf_bw"] == pytest.approx(1.0, abs=0.01)
    assert m["ik_marker_rmse_cm"] < 0.1
    assert r.verdicts["overall"] == "pass", r.verdicts


def test_feet_2cm_through_floor(skeleton):
    q = still(skeleton)
    q[:, skeleton.layout.base_xyz_q[2]] -= 0.02
    r = audit_trial(marker_trial(skeleton, q))
    # standing_q already sinks the soles by the static sphere compression (< 0.1 mm)
    assert r.metrics["penetration_max_mm"] == pytest.approx(20.0, abs=0.5)
    assert r.verdicts["penetration_max_mm"] == "fail"


def test_3cm_float(skeleton):
    q = still(skeleton)
    q[:, skeleton.layout.base_xyz_q[2]] += 0.03
    r = audit_trial(marker_trial(skeleton, q))
    assert r.metrics["floating_max_mm"] == pytest.approx(30.0, abs=0.5)
    assert r.verdicts["floating_max_mm"] == "fail"
    # nothing within reach of the ground holds the body up: residual = body weight
    assert r.metrics["residual_force_peak_n"] == pytest.approx(skeleton.weight_n, rel=0.01)


def test_marker_pipeline_splits_grf_between_feet(skeleton):
    """A lateral sway that unloads each foot in turn; one 'plate' per foot reads the simulated
    per-foot GRF and COP: the per-foot estimate from markers must follow it."""
    L = skeleton.layout
    q0 = skeleton.standing_q()[L.joint_q]
    col = {n: list(L.joint_q).index(L.q_index(n)) for n in
           ("hip_adduction_l", "hip_adduction_r", "subtalar_inversion_l", "subtalar_inversion_r")}

    def ref(t):
        q, a = q0.copy(), 0.12 * np.sin(2 * np.pi * 1.5 * t)
        q[col["hip_adduction_l"]] += a
        q[col["hip_adduction_r"]] -= a
        q[col["subtalar_inversion_l"]] -= a
        q[col["subtalar_inversion_r"]] += a
        return q

    ro = simulate(skeleton, 120, ref)
    sim = audit_rollout(ro).series
    assert sim["grf_l"][:, 2].min() < 1.0 and sim["grf_r"][:, 2].min() < 1.0  # each foot lifts

    def per_foot(key):
        return np.stack([np.concatenate([sim[f"{key}_{s}"], sim[f"{key}_{s}"][-1:]]) for s in "lr"])

    n = ro.x.shape[0]
    plates = ForcePlates(grf=per_foot("grf"), cop=per_foot("cop"), free_moment=np.zeros((2, n)),
                         rate_hz=1.0 / ro.dt)
    trial = Trial(marker_names=MARKERS, p_WM=ro.markers, mask=np.ones(ro.markers.shape[:2], bool),
                  rate_hz=1.0 / ro.dt, height_m=1.75, mass_kg=75.0, force_plates=plates, source="sway")
    m = audit_trial(trial, smooth_hz=20.0).metrics
    g = m["grf_vs_plates"]
    # measured: r_z = 0.97, RMSE_z 5.4 % BW, residual peak 8 N
    assert g["correlation"]["z"] > 0.9 and g["rmse_pct_bw"]["z"] < 10.0
    assert m["residual_force_peak_n"] < 20.0


def test_ballistic_flight_is_not_floating(skeleton):
    """Feet 10-20 cm up while the whole body falls freely: no floating, and no residual."""
    q = still(skeleton)
    t = np.arange(len(q)) / 100.0
    v0 = 0.5 * 9.81 * t[-1]  # up and back down to the start height
    q[:, skeleton.layout.base_xyz_q[2]] += 0.1 + v0 * t - 0.5 * 9.81 * t**2
    r = audit_trial(marker_trial(skeleton, q), smooth_hz=None)  # exact derivatives of a parabola
    assert r.metrics["floating_max_mm"] == 0.0
    assert r.metrics["residual_force_peak_n"] < 1.0


def test_friction_limits_the_estimated_forces(skeleton):
    """The whole body accelerating forward at 0.5 m/s² needs m a = 37.5 N of friction: available
    with μ = 0.8, not with μ = 0.02 (at most ≈ 0.02 W = 14.7 N, so ≈ 23 N stays residual)."""
    q = still(skeleton)
    t = np.arange(len(q)) / 100.0
    q[:, skeleton.layout.base_xyz_q[0]] += 0.5 * 0.5 * t**2
    trial = marker_trial(skeleton, q)
    assert audit_trial(trial, mu=0.8, smooth_hz=None).metrics["residual_force_peak_n"] < 1.0
    low = audit_trial(trial, mu=0.02, smooth_hz=None).metrics
    assert 20.0 < low["residual_force_peak_n"] < 25.0
    assert low["friction_cone_violation"] < 1e-6  # the QP stays inside the cones


def test_stance_foot_sliding_5mm_per_frame(skeleton):
    q = still(skeleton)
    q[:, skeleton.layout.base_xyz_q[0]] += 0.005 * np.arange(len(q))
    r = audit_trial(marker_trial(skeleton, q))
    assert r.metrics["foot_skate_mm_per_frame"] == pytest.approx(5.0, abs=0.25)
    assert r.metrics["foot_skate_pct_contact"] > 90.0
    assert r.verdicts["foot_skate_pct_contact"] == "fail"
    assert r.metrics["penetration_max_mm"] < 1.0


def test_marker_pipeline_recovers_simulated_grf(skeleton):
    """IK + smoothing + contact QP on the markers of one of our rollouts, with the simulated
    contact forces as the 'force plates': the estimate must follow the simulator's GRF."""
    ro = simulate(skeleton, 80, squat_ref(skeleton))
    f, p = ro.contact_force, np.nan_to_num(ro.contact_point)
    total, moment = f.sum(axis=1), np.cross(p, f).sum(axis=1)
    cop = np.stack([-moment[:, 1] / total[:, 2], moment[:, 0] / total[:, 2], 0 * total[:, 2]], axis=1)
    total, cop = np.concatenate([total, total[-1:]]), np.concatenate([cop, cop[-1:]])
    n = total.shape[0]
    # one plate under both feet, reading the simulator's total force and centre of pressure
    plates = ForcePlates(grf=total[None], cop=cop[None], free_moment=np.zeros((1, n)),
                         rate_hz=1.0 / ro.dt)
    trial = Trial(marker_names=MARKERS, p_WM=ro.markers, mask=np.ones(ro.markers.shape[:2], bool),
                  rate_hz=1.0 / ro.dt, height_m=1.75, mass_kg=75.0, force_plates=plates,
                  source="rollout markers")
    m = audit_trial(trial, smooth_hz=20.0).metrics
    g = m["grf_vs_plates"]
    # measured: r = 0.98 (x, z), vertical RMSE 6.2 % BW (filter and edge effects at the 1.6 BW peak)
    assert g["correlation"]["z"] > 0.95 and g["correlation"]["x"] > 0.95
    assert g["rmse_pct_bw"]["z"] < 10.0
    assert m["residual_force_peak_n"] < 5.0 and m["ik_marker_rmse_cm"] < 0.01


def test_force_plates_compared(skeleton):
    T = 30
    W = skeleton.weight_n
    grf = np.zeros((1, 3 * T, 3))
    grf[0, :, 2] = 0.9 * W  # plates read 10 % BW low, at 3x the marker rate
    plates = ForcePlates(grf=grf, cop=np.zeros((1, 3 * T, 3)), free_moment=np.zeros((1, 3 * T)),
                         rate_hz=300.0)
    r = audit_trial(marker_trial(skeleton, still(skeleton, T), force_plates=plates))
    g = r.metrics["grf_vs_plates"]
    assert g["rmse_pct_bw"]["z"] == pytest.approx(10.0, abs=0.2)
    assert g["rmse_pct_bw"]["x"] < 0.2
    assert r.verdicts["grf_vs_plates_rmse_pct_bw"] == "warn"
    assert g["plate_peak_vgrf_bw"] == [pytest.approx(0.9)]
    assert r.metrics["measured_peak_vgrf_bw"] == pytest.approx(0.9)


def test_force_plates_that_cannot_be_compared_say_why(skeleton):
    """Plates giving the force on the plate (−Z) are present but unusable: the result says why
    instead of null, and no plate verdict is given."""
    T = 20
    grf = np.zeros((1, T, 3))
    grf[0, :, 2] = -skeleton.weight_n
    plates = ForcePlates(grf=grf, cop=np.zeros((1, T, 3)), free_moment=np.zeros((1, T)), rate_hz=100.0)
    r = audit_trial(marker_trial(skeleton, still(skeleton, T), force_plates=plates))
    g = r.metrics["grf_vs_plates"]
    assert "rmse_pct_bw" not in g and "force on the plate" in g["reason"]
    assert g["plates"] == 1 and r.metrics["measured_peak_vgrf_bw"] == pytest.approx(-1.0)
    assert "grf_vs_plates_rmse_pct_bw" not in r.verdicts
    # loaded only after the trial's last frame: present, with the reason
    late = np.zeros((1, 2 * T, 3))
    late[0, T + 5:, 2] = skeleton.weight_n
    plates = ForcePlates(grf=late, cop=np.zeros((1, 2 * T, 3)), free_moment=np.zeros((1, 2 * T)),
                         rate_hz=100.0)
    g = audit_trial(marker_trial(skeleton, still(skeleton, T), force_plates=plates)).metrics["grf_vs_plates"]
    assert "only outside the analysed frames" in g["reason"]
    assert g["measured_peak_vgrf_bw"] == pytest.approx(1.0)


def test_trial_with_gaps_is_audited_segment_by_segment(skeleton, tmp_path):
    """Standing still with the pelvis markers missing for the first 0.1 s and every marker missing
    for 0.2 s in the middle: two segments are audited, both pass as the unbroken trial does, and
    the report names them."""
    T = 60
    trial = marker_trial(skeleton, still(skeleton, T))
    trial.mask[:10, :3] = False
    trial.mask[25:45] = False
    trial.p_WM[~trial.mask] = np.nan
    r = audit_trial(trial)
    m = r.metrics
    assert [(s["start_s"], s["stop_s"], s["frames"]) for s in m["segments"]] == [
        (0.10, 0.24, 15), (0.45, 0.59, 15)]
    assert m["num_frames"] == 30 and m["frames_in_file"] == T
    assert m["frames_analysed_pct"] == pytest.approx(50.0)
    assert m["ik_converged_pct"] == pytest.approx(100.0)
    assert m["ik_markers_missing"] == []
    assert r.series["t"].shape == (30,) and r.series["t"][15] == pytest.approx(0.45)
    assert m["residual_force_peak_n"] < 5.0 and m["foot_skate_mm_per_frame"] < 0.1
    assert r.verdicts["overall"] == "pass"
    text = write_report(tmp_path, [r]).read_text()
    assert "Analysed 50 % of 60 frames: 0.10-0.24 s (15 frames), 0.45-0.59 s (15 frames)" in text
    header, cols, data = read_mot(tmp_path / "synthetic.c3d_ik.mot")
    assert data.shape[0] == 30 and np.isfinite(data).all()


def test_trial_with_a_subset_of_markers(skeleton):
    """No PSIS markers, no trunk markers, RTOE masked in every frame: audited with what is there,
    the missing markers named."""
    qs = still(skeleton, 20)
    full = marker_trial(skeleton, qs)
    keep = [i for i, n in enumerate(MARKERS) if n not in ("LPSI", "RPSI", "C7", "T10", "CLAV", "STRN")]
    mask = full.mask[:, keep].copy()
    names = tuple(MARKERS[i] for i in keep)
    mask[:, names.index("RTOE")] = False
    p = np.where(mask[..., None], full.p_WM[:, keep], np.nan)
    r = audit_trial(Trial(marker_names=names, p_WM=p, mask=mask, rate_hz=100.0, height_m=1.75,
                          mass_kg=75.0, source="subset.trc"))
    m = r.metrics
    assert m["ik_markers_missing"] == ["LPSI", "RPSI", "RTOE", "C7", "T10", "CLAV", "STRN"]
    assert m["ik_marker_rmse_cm"] < 0.1 and m["frames_analysed_pct"] == 100.0
    assert m["penetration_max_mm"] < 2.0 and m["residual_force_peak_n"] < 5.0


def test_force_plates_compared_per_foot(skeleton):
    """One plate under the left foot only: compared with the left foot's estimate, the right foot
    (off the plates) does not count."""
    T = 20
    ref = audit_trial(marker_trial(skeleton, still(skeleton, T))).series
    grf = np.zeros((2, T, 3))
    cop = np.full((2, T, 3), np.nan)
    grf[0], cop[0] = ref["grf_l"], ref["cop_l"]  # plate 1 stays unloaded
    plates = ForcePlates(grf=grf, cop=cop, free_moment=np.zeros((2, T)), rate_hz=100.0)
    g = audit_trial(marker_trial(skeleton, still(skeleton, T), force_plates=plates)).metrics["grf_vs_plates"]
    assert g["samples"] == T
    assert max(g["rmse_pct_bw"].values()) < 0.01  # vs 50 % BW if the right foot were counted
    # the measured COP 0.2 m behind the estimated one (at the heel): still the left foot's plate
    cop[0, :, 0] -= 0.2
    plates = ForcePlates(grf=grf, cop=cop, free_moment=np.zeros((2, T)), rate_hz=100.0)
    g = audit_trial(marker_trial(skeleton, still(skeleton, T), force_plates=plates)).metrics["grf_vs_plates"]
    assert g["samples"] == T and max(g["rmse_pct_bw"].values()) < 0.01
    cop[0, :, 0] -= 0.2  # 0.4 m away: no foot on it, the whole load counts as missed
    plates = ForcePlates(grf=grf, cop=cop, free_moment=np.zeros((2, T)), rate_hz=100.0)
    g = audit_trial(marker_trial(skeleton, still(skeleton, T), force_plates=plates)).metrics["grf_vs_plates"]
    assert g["rmse_pct_bw"]["z"] == pytest.approx(50.0, rel=0.05)


def test_report_and_opensim_exports(tmp_path, squat, skeleton):
    trial = marker_trial(skeleton, still(skeleton, 20),
                         events=(GaitEvent("l", "foot_strike", 0.02), GaitEvent("l", "foot_strike", 0.15)))
    results = [audit_rollout(squat, name="squat rollout"), audit_trial(trial, name="static trial")]
    path = write_report(tmp_path, results)
    text = path.read_text()
    assert "squat rollout" in text and "OpenSim RRA" in text and "![GRF](squat_rollout_grf.png)" in text
    for f in ("squat_rollout_grf.png", "squat_rollout_residuals.png",
              "squat_rollout_markers.trc", "static_trial_ik.mot", "static_trial_grf_external_loads.xml"):
        assert (tmp_path / f).is_file(), f

    # the band plot needs the packaged normative curves; without them the report says so
    assert (tmp_path / "squat_rollout_angles.png").is_file() == NORMATIVE_PATH.is_file()
    assert ("normative Free-speed band" in text) == NORMATIVE_PATH.is_file()
    header, cols, data = read_mot(tmp_path / "squat_rollout_ik.mot")
    assert header["inDegrees"] == "yes" and cols[0] == "time"
    knee = skeleton.layout.q_index("knee_flexion_l")
    np.testing.assert_allclose(data[:, cols.index("knee_flexion_l")], np.degrees(squat.x[:40, knee]), atol=1e-5)
    header, cols, data = read_mot(tmp_path / "squat_rollout_grf.mot")
    assert cols[:7] == ["time", "ground_force_vx", "ground_force_vy", "ground_force_vz",
                        "ground_force_px", "ground_force_py", "ground_force_pz"]
    assert "1_ground_force_vy" in cols and "1_ground_torque_y" in cols
    # OpenSim is Y up: the vertical forces of both feet sum to the simulated vertical contact force
    total = data[:, cols.index("ground_force_vy")] + data[:, cols.index("1_ground_force_vy")]
    np.testing.assert_allclose(total, squat.contact_force[:, :, 2].sum(axis=1), rtol=1e-6)
    lines = (tmp_path / "squat_rollout_markers.trc").read_text().splitlines()
    assert lines[0].startswith("PathFileType\t4") and lines[2].split("\t")[4] == "mm"
    row = lines[6].split("\t")  # frame 1: LASI x, y (up), z (right) in mm
    p = squat.markers[0, 0] * 1e3
    np.testing.assert_allclose([float(v) for v in row[2:5]], [p[0], p[2], -p[1]], atol=1e-3)
    saved = json.loads((tmp_path / "audit.json").read_text())
    assert [s["name"] for s in saved] == ["squat rollout", "static trial"]


def test_cli_json_and_bad_inputs(tmp_path, standing, skeleton, capsys):
    good = standing.save(tmp_path / "standing.npz")
    assert main(["audit", str(good), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    keys = {"residual_force_peak_n", "residual_force_rms_n", "residual_moment_peak_nm",
            "penetration_max_mm", "floating_max_mm", "foot_skate_mm_per_frame",
            "friction_cone_violation", "joint_limit_violation_deg_s", "peak_vgrf_bw",
            "grf_vs_plates", "ik_marker_rmse_cm", "verdicts"}
    assert len(out) == 1 and keys <= set(out[0])
    assert audit_path(good).metrics["residual_force_peak_n"] < 1e-3
    # our TRC export read back by gaitdrake.io.mocap (Y-up lab detected) audits like the original

    trc = write_trc(tmp_path / "still.trc", MARKERS, marker_trial(skeleton, still(skeleton, 20)).p_WM, 100.0)
    assert main(["audit", str(trc)]) == 0
    assert "still.trc: PASS" in capsys.readouterr().out
    slid = still(skeleton, 20)
    slid[:, skeleton.layout.base_xyz_q[0]] += 0.005 * np.arange(20)
    trc = write_trc(tmp_path / "slide.trc", MARKERS, marker_trial(skeleton, slid).p_WM, 100.0)
    assert main(["audit", str(trc), "--report", str(tmp_path / "rep")]) == 0
    assert "foot_skate_pct_contact (fail)" in capsys.readouterr().out
    assert main(["audit", str(trc), "--strict"]) == 1  # a fail verdict, for CI
    capsys.readouterr()
    assert (tmp_path / "rep" / "report.md").is_file()
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    (tmp_path / "notes.txt").write_text("hello")
    for bad, words in ((tmp_path / "missing.npz", "no such"), (tmp_path / "other.npz", "missing field"),
                       (tmp_path / "notes.txt", "unsupported")):
        assert main(["audit", str(bad)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("gaitdrake: error:") and words in err and "Traceback" not in err
        assert str(bad.name) in err
    assert main(["audit", str(good), "--mu", "-1"]) == 2
    with pytest.raises(DataError, match="need at least 3 frames"):
        audit_trial(marker_trial_short())
    two = marker_trial(skeleton, still(skeleton, 5))
    two.mask[:, 2:] = False  # only LASI and RASI seen: nothing to place a body on
    with pytest.raises(DataError, match=r"synthetic.c3d: IK: no run of at least"):
        audit_trial(two)


def marker_trial_short():
    p = np.zeros((2, 1, 3))
    return Trial(marker_names=("LASI",), p_WM=p, mask=np.ones((2, 1), bool), rate_hz=100.0,
                 source="short.trc")


def test_report_without_normative_curves(tmp_path, standing, monkeypatch):
    monkeypatch.setattr(rep, "NORMATIVE_PATH", tmp_path / "none.json")
    text = write_report(tmp_path / "r", [audit_rollout(standing, name="s")]).read_text()
    assert "joint-angle band plot left out" in text
    assert not (tmp_path / "r" / "s_angles.png").exists()
    assert (tmp_path / "r" / "s_grf.mot").is_file()

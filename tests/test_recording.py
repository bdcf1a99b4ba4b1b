"""Rerun recordings read back with rerun's own chunk reader, the view CLI and the stick figure."""
import os
import subprocess
import sys

import matplotlib.image as mpimg
import numpy as np
import pytest
import rerun as rr
from pydrake.geometry import Capsule, Role
from scipy.spatial.transform import Rotation

from gaitdrake.body.skeleton import JOINTS, MARKERS, MarkerKinematics
from gaitdrake.cli.main import main
from gaitdrake.errors import DataError
from gaitdrake.io.mocap import read_trial
from gaitdrake.io.records import ForcePlates, GaitEvent, Rollout, Trial
from gaitdrake.io.trc import write_trc
from gaitdrake.viz.recording import INTERPOLATED_RGB, read_recording, record_rollouts, record_trial
from gaitdrake.viz.stickfigure import stick_figure_png

N_STEPS = 40


def _simulate(skeleton, n_steps: int, kp: float = 3000.0):
    """A Drake rollout from the standing pose under joint PD, with per-sphere contact forces and
    points taken from the plant's contact results: (x [n+1, 42], u [n, 15], f [n, 8, 3], p [n, 8, 3])."""
    plant, diagram, L = skeleton.plant, skeleton.diagram, skeleton.layout
    ctx = diagram.CreateDefaultContext()
    pctx = plant.GetMyContextFromRoot(ctx)
    x0 = skeleton.standing_x()
    plant.SetPositionsAndVelocities(pctx, x0)
    sphere_of = {s.geometry_id: k for k, s in enumerate(skeleton.foot_spheres)}
    xs, us, fs, ps = [x0], [], [], []
    for _ in range(n_steps):
        u = kp * (x0[L.joint_q] - xs[-1][L.joint_q])
        diagram.get_input_port(0).FixValue(ctx, u)
        ctx.SetDiscreteState(diagram.EvalUniquePeriodicDiscreteUpdate(ctx).get_vector().value())
        results = plant.get_contact_results_output_port().Eval(pctx)
        f, p = np.zeros((8, 3)), np.full((8, 3), np.nan)
        for i in range(results.num_point_pair_contacts()):
            info = results.point_pair_contact_info(i)
            pair = info.point_pair()
            # contact_force() acts on body B: the sphere gets it with a minus sign when it is A.
            k, sign = ((sphere_of[pair.id_A], -1.0) if pair.id_A in sphere_of
                       else (sphere_of[pair.id_B], 1.0))
            f[k], p[k] = sign * info.contact_force(), info.contact_point()
        xs.append(plant.GetPositionsAndVelocities(pctx).copy())
        us.append(u)
        fs.append(f)
        ps.append(p)
    return np.array(xs), np.array(us), np.array(fs), np.array(ps)


@pytest.fixture(scope="module")
def standing(skeleton):
    x, u, f, p = _simulate(skeleton, N_STEPS)
    mk = MarkerKinematics(skeleton)
    markers = np.array([mk.positions(q) for q in x[:, :skeleton.layout.nq]])
    rng = np.random.default_rng(7)
    measured = markers + 0.01 * rng.standard_normal(markers.shape)
    measured[5:9, 3] = np.nan  # a gap in RPSI
    return Rollout(x=x, u=u, contact_force=f, contact_point=p, markers=markers, dt=skeleton.dt,
                   marker_names=MARKERS, measured=measured)


@pytest.fixture(scope="module")
def flight(skeleton):
    """Thrown upward: no sphere touches the ground in any step."""
    T = 12
    x = np.repeat(skeleton.standing_x()[None], T + 1, axis=0)
    x[:, skeleton.layout.base_xyz_q[2]] += 0.3 + 0.5 * np.arange(T + 1) * skeleton.dt
    mk = MarkerKinematics(skeleton)
    markers = np.array([mk.positions(q) for q in x[:, :skeleton.layout.nq]])
    return Rollout(x=x, u=np.zeros((T, 15)), contact_force=np.zeros((T, 8, 3)),
                   contact_point=np.full((T, 8, 3), np.nan), markers=markers, dt=skeleton.dt,
                   marker_names=MARKERS)


@pytest.fixture(scope="module")
def recorded(standing, flight, tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "two.rrd"
    losses = {"elbo": np.array([5.0, 4.0, 3.5, np.nan, 3.0]), "kl": np.arange(5.0),
              "val/rmse_cm": np.array([[2, 4.5], [4, 3.9]])}
    out = record_rollouts(path, [standing, flight], ["stand", "fly"], losses=losses)
    return out, read_recording(out), losses


def _positions(entity, component):
    return [np.array(row, dtype=float).reshape(-1, 3) for row in entity.columns[component]]


def test_entities_timeline_and_blueprint(recorded, standing, skeleton):
    path, ents, _ = recorded
    z_up = [[d.value for d in rr.ViewCoordinates.FLU.coordinates]]  # Drake: X fwd, Y left, Z up
    assert ents["world"].static["ViewCoordinates:xyz"] == z_up
    assert "world/ground" in ents
    for name in ("stand", "fly"):
        for sub in ("skeleton/pelvis", "skeleton/torso/head", "skeleton/femur_l/thigh",
                    "markers/simulated", "contact/points", "contact/spheres", "contact/total",
                    "contact/foot_l", "contact/foot_r", "contact/cop"):
            assert f"world/{name}/{sub}" in ents, sub
        assert f"plots/{name}/joint_angles/knee_flexion_r" in ents
        assert f"plots/{name}/joint_torques/hip_flexion_l" in ents
        assert f"plots/{name}/grf/total/z" in ents
    assert "world/stand/markers/measured" in ents and "world/stand/markers/error" in ents
    assert "world/fly/markers/measured" not in ents  # it has no measured data
    assert "plots/stand/marker_error/LASI" in ents
    T = N_STEPS
    ent = ents["world/stand/markers/simulated"]
    np.testing.assert_allclose(ent.times["sim_time"], np.arange(T + 1) * skeleton.dt, atol=1e-9)
    assert len(ents["world/stand/skeleton/calcn_r"].times["sim_time"]) == T + 1
    # contact of step k is logged at t_{k+1}; torques at t_k
    np.testing.assert_allclose(ents["world/stand/contact/spheres"].times["sim_time"],
                               np.arange(1, T + 1) * skeleton.dt, atol=1e-9)
    assert len(ents["plots/stand/joint_torques/knee_flexion_l"].times["sim_time"]) == T
    reader = rr.chunk.RrdReader(path)
    assert [s.application_id for s in reader.recordings()] == ["gaitdrake"]
    (bp,) = reader.blueprints()
    views = {}
    for chunk in reader.stream(store=bp):
        batch = chunk.to_record_batch()
        if "ViewBlueprint:class_identifier" in batch.schema.names:
            views[batch.column("ViewBlueprint:display_name").to_pylist()[-1][0]] = (
                batch.column("ViewBlueprint:class_identifier").to_pylist()[-1][0],
                batch.column("ViewBlueprint:space_origin").to_pylist()[-1][0])
    assert views["world"] == ("3D", "world")
    for title in ("joint angles (deg)", "joint torques (N m)", "GRF (body weights)",
                  "marker error (cm)", "training losses (timeline: iteration)"):
        assert views[title][0] == "TimeSeries", title


def test_rerun_cli_verifies_the_recordings(recorded, tmp_path):
    trial_path = record_trial(tmp_path / "trial.rrd", _trial())
    for path in (recorded[0], trial_path):
        # rerun's own loader checks every chunk against the archetype schemas
        proc = subprocess.run([sys.executable, "-m", "rerun_cli", "rrd", "verify", str(path)],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        assert "verified without error" in proc.stderr + proc.stdout


def test_every_visual_geometry_is_logged_in_its_body_frame(recorded, skeleton):
    _, ents, _ = recorded
    plant, inspector = skeleton.plant, skeleton.scene_graph.model_inspector()
    n = 0
    for body in ("pelvis", "torso", "femur_l", "femur_r", "tibia_l", "tibia_r", "calcn_l", "calcn_r"):
        frame = plant.GetBodyFrameIdOrThrow(plant.GetBodyByName(body).index())
        for gid in inspector.GetGeometries(frame, Role.kIllustration):
            n += 1
            ent = ents[f"world/stand/skeleton/{body}/{inspector.GetName(gid).split('::')[-1]}"]
            np.testing.assert_allclose(ent.static["Transform3D:translation"][0],
                                       inspector.GetPoseInFrame(gid).translation(), atol=1e-6)
            shape = inspector.GetShape(gid)
            if isinstance(shape, Capsule):
                assert ent.static["Capsules3D:lengths"][0] == pytest.approx(shape.length(), rel=1e-6)
                assert ent.static["Capsules3D:translations"][0][2] == pytest.approx(
                    -0.5 * shape.length(), rel=1e-6)
    assert n == 11  # the SDF's visuals: pelvis, trunk, head, 2 arms, 2 thighs, 2 shanks, 2 feet
    spheres = ents["world/stand/skeleton/calcn_l/contact_spheres"].static
    np.testing.assert_allclose(spheres["Ellipsoids3D:centers"],
                               [s.p_BS for s in skeleton.foot_spheres[:4]], atol=1e-6)


def test_body_poses_match_the_floating_base_state(recorded, standing, skeleton):
    _, ents, _ = recorded
    L = skeleton.layout
    pelvis = ents["world/stand/skeleton/pelvis"]
    # the RPY floating joint puts the pelvis origin at q[pelvis_x..z], rotated Rz(y) Ry(p) Rx(r)
    np.testing.assert_allclose(np.array(pelvis.columns["Transform3D:translation"]).reshape(-1, 3),
                               standing.x[:, L.base_xyz_q], atol=1e-6)
    q_rec = np.array(pelvis.columns["Transform3D:quaternion"]).reshape(-1, 4)
    q_ref = Rotation.from_euler("xyz", standing.x[:, L.base_rpy_q]).as_quat()
    np.testing.assert_allclose(np.abs(np.sum(q_rec * q_ref, axis=1)), 1.0, atol=1e-6)


def test_marker_positions_and_errors_equal_the_source(recorded, standing):
    _, ents, _ = recorded
    sim = _positions(ents["world/stand/markers/simulated"], "Points3D:positions")
    np.testing.assert_allclose(np.stack(sim), standing.markers, atol=1e-6)  # float32 storage
    assert ents["world/stand/markers/simulated"].static["Points3D:labels"] == list(standing.marker_names)
    measured = ents["world/stand/markers/measured"]
    meas = _positions(measured, "Points3D:positions")
    ok = np.isfinite(standing.measured).all(-1)
    assert [len(m) for m in meas] == list(ok.sum(1))  # the gap is left out of frames 5..8
    np.testing.assert_allclose(np.concatenate(meas), standing.measured[ok], atol=1e-6)
    names = list(standing.marker_names)
    assert measured.columns["Points3D:labels"][6] == names[:3] + names[4:]
    assert measured.columns["Points3D:labels"][0] == names
    strips = ents["world/stand/markers/error"].columns["LineStrips3D:strips"]
    assert [len(s) for s in strips[:10]] == [20] * 5 + [19] * 4 + [20]
    np.testing.assert_allclose(strips[6][0], [standing.measured[6, 0], standing.markers[6, 0]],
                               atol=1e-6)
    rmse = np.array(ents["plots/stand/marker_error/RMSE"].columns["Scalars:scalars"]).ravel()
    e2 = np.sum((standing.measured - standing.markers) ** 2, axis=-1)
    np.testing.assert_allclose(rmse, 100 * np.sqrt(np.nanmean(e2, axis=1)), rtol=1e-9)
    err = np.array(ents["plots/stand/marker_error/LTOE"].columns["Scalars:scalars"]).ravel()
    m = standing.marker_names.index("LTOE")
    np.testing.assert_allclose(err, 100 * np.linalg.norm(standing.measured[:, m] - standing.markers[:, m],
                                                         axis=1), rtol=1e-9)


def test_contact_forces_grf_and_cop(recorded, standing, skeleton):
    _, ents, _ = recorded
    f, p = standing.contact_force, standing.contact_point
    arrows = ents["world/stand/contact/spheres"]
    k = N_STEPS - 1
    on = np.isfinite(p[k]).all(1)
    assert on.sum() >= 4  # standing: both feet down
    np.testing.assert_allclose(np.array(arrows.columns["Arrows3D:vectors"][k]), f[k, on] * 1e-3,
                               rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(np.array(arrows.columns["Arrows3D:origins"][k]), p[k, on], atol=1e-6)
    names = [s.name for s in skeleton.foot_spheres]
    assert arrows.columns["Arrows3D:labels"][k] == [n for n, o in zip(names, on) if o]
    fz_bw = np.array(ents["plots/stand/grf/total/z"].columns["Scalars:scalars"]).ravel()
    np.testing.assert_allclose(fz_bw, f[:, :, 2].sum(1) / (standing.mass_kg * 9.81), rtol=1e-9)
    assert fz_bw[-1] == pytest.approx(1.0, abs=0.05)  # quiet stance carries body weight
    left = np.array(ents["plots/stand/grf/l/z"].columns["Scalars:scalars"]).ravel()
    np.testing.assert_allclose(left, f[:, :4, 2].sum(1) / (standing.mass_kg * 9.81), rtol=1e-9)
    cop = np.array(ents["world/stand/contact/cop"].columns["Points3D:positions"][k])[0]
    w = np.where(on, f[k, :, 2], 0.0)
    np.testing.assert_allclose(cop, (w[on, None] * p[k, on]).sum(0) / w.sum(), atol=1e-6)
    total = np.array(ents["world/stand/contact/total"].columns["Arrows3D:vectors"][k])[0]
    np.testing.assert_allclose(total, f[k].sum(0) * 1e-3, rtol=1e-5)


def test_rollout_in_flight_records_without_contact(recorded, flight):
    _, ents, _ = recorded
    T = flight.u.shape[0]
    for sub in ("points", "spheres", "total", "foot_l", "cop"):
        ent = ents[f"world/fly/contact/{sub}"]
        assert len(ent.times["sim_time"]) == T
        comp = "Points3D:positions" if sub in ("points", "cop") else "Arrows3D:vectors"
        assert all(len(row) == 0 for row in ent.columns[comp])
    assert np.all(np.array(ents["plots/fly/grf/total/z"].columns["Scalars:scalars"]) == 0.0)
    sim = _positions(ents["world/fly/markers/simulated"], "Points3D:positions")
    np.testing.assert_allclose(np.stack(sim), flight.markers, atol=1e-6)


def test_joint_series_and_losses(recorded, standing, skeleton):
    _, ents, losses = recorded
    j = skeleton.layout.q_index("ankle_dorsiflexion_l")
    angles = np.array(ents["plots/stand/joint_angles/ankle_dorsiflexion_l"].columns["Scalars:scalars"])
    np.testing.assert_allclose(angles.ravel(), np.degrees(standing.x[:, j]), rtol=1e-9)
    tau = np.array(ents["plots/stand/joint_torques/knee_flexion_r"].columns["Scalars:scalars"])
    np.testing.assert_allclose(tau.ravel(), standing.u[:, JOINTS.index("knee_flexion_r")], rtol=1e-9)
    elbo = ents["training/elbo"]
    np.testing.assert_array_equal(elbo.times["iteration"], np.arange(5))
    np.testing.assert_allclose(np.array(elbo.columns["Scalars:scalars"]).ravel(), losses["elbo"],
                               equal_nan=True)
    val = ents["training/val/rmse_cm"]
    np.testing.assert_array_equal(val.times["iteration"], [2, 4])
    np.testing.assert_allclose(np.array(val.columns["Scalars:scalars"]).ravel(), [4.5, 3.9])


def _trial():
    T, M = 30, 3
    t = np.arange(T) / 100.0
    p = np.zeros((T, M, 3))
    p[:, :, 0] = t[:, None] * 1.2 + np.arange(M)
    p[:, :, 2] = 0.1 + 0.05 * np.sin(10 * t)[:, None]
    mask = np.ones((T, M), bool)
    mask[10:13, 1] = False
    p[~mask] = np.nan
    interp = np.zeros((T, M), bool)
    interp[20:22, 2] = True
    grf = np.zeros((1, 2 * T, 3))
    grf[0, 10:40, 2] = 700.0
    cop = np.full((1, 2 * T, 3), np.nan)
    cop[0, 10:40] = [0.3, 0.1, 0.0]
    plates = ForcePlates(grf=grf, cop=cop, free_moment=np.zeros((1, 2 * T)), rate_hz=200.0)
    return Trial(marker_names=("LHEE", "LTOE", "RHEE"), p_WM=p, mask=mask, rate_hz=100.0,
                 interpolated=interp, mass_kg=70.0, force_plates=plates, source="memory",
                 events=(GaitEvent("l", "foot_off", 0.2), GaitEvent("l", "foot_strike", 0.05)))


def test_trial_recording(tmp_path):
    trial = _trial()
    ents = read_recording(record_trial(tmp_path / "t.rrd", trial, name="walk 1"))
    name = "walk\\ 1"  # the space is escaped in the entity path
    pts = ents[f"world/{name}/markers/measured"]
    assert len(pts.times["sim_time"]) == trial.num_frames
    ok = np.isfinite(trial.p_WM).all(-1)
    np.testing.assert_allclose(np.concatenate(_positions(pts, "Points3D:positions")),
                               trial.p_WM[ok], atol=1e-6)
    assert pts.columns["Points3D:labels"][11] == ["LHEE", "RHEE"]  # LTOE masked in 10..12
    assert pts.columns["Points3D:labels"][0] == ["LHEE", "LTOE", "RHEE"]
    colors = pts.columns["Points3D:colors"]
    assert colors[20][2] != colors[19][2] and colors[20][0] == colors[19][0]
    assert ((colors[20][2] >> 8) & 0xFF) == INTERPOLATED_RGB[2]  # packed RGBA
    plate = ents[f"world/{name}/force_plates/plate_0"]
    assert [len(v) for v in plate.columns["Arrows3D:vectors"]].count(1) == 30  # loaded frames
    np.testing.assert_allclose(plate.columns["Arrows3D:vectors"][10][0], [0, 0, 0.7], atol=1e-6)
    fz = np.array(ents[f"plots/{name}/grf/plate_0/z"].columns["Scalars:scalars"]).ravel()
    assert fz.max() == pytest.approx(700.0 / (70.0 * 9.81))
    events = ents[f"events/{name}"]
    assert events.columns["TextLog:text"] == [["l foot_strike"], ["l foot_off"]]
    np.testing.assert_allclose(events.times["sim_time"], [0.05, 0.2])


def test_bad_paths_and_inputs_give_clear_errors(tmp_path, standing):
    with pytest.raises(DataError, match="does not exist"):
        record_rollouts(tmp_path / "nowhere" / "x.rrd", [standing])
    with pytest.raises(DataError, match=r"x\.txt.*\.rrd"):
        record_rollouts(tmp_path / "x.txt", [standing])
    with pytest.raises(DataError, match="no rollouts"):
        record_rollouts(tmp_path / "x.rrd", [])
    with pytest.raises(DataError, match="distinct"):
        record_rollouts(tmp_path / "x.rrd", [standing, standing], ["a", "a"])
    bad = Rollout(x=standing.x[:, :30], u=standing.u, contact_force=standing.contact_force,
                  contact_point=standing.contact_point, markers=standing.markers, dt=standing.dt)
    with pytest.raises(DataError, match=r"rollout 'broken'.*x has shape"):
        record_rollouts(tmp_path / "x.rrd", [standing, bad], ["fine", "broken"])
    assert not (tmp_path / "x.rrd").exists()  # no partial recording left behind
    with pytest.raises(DataError, match="no such recording"):
        read_recording(tmp_path / "missing.rrd")
    junk = tmp_path / "junk.rrd"
    junk.write_bytes(b"not a recording at all")
    with pytest.raises(DataError, match="junk.rrd"):
        read_recording(junk)
    with pytest.raises(DataError, match=r"losses\['elbo'\]"):
        record_rollouts(tmp_path / "y.rrd", [standing], losses={"elbo": np.zeros((3, 3))})
    with pytest.raises(DataError, match=r"losses\['val'\].*non-integers"):
        record_rollouts(tmp_path / "y.rrd", [standing], losses={"val": [[0.5, 1.0]]})


def test_view_cli_rollout_and_run_folder(tmp_path, standing, flight, capsys):
    npz = standing.save(tmp_path / "stand.npz")
    assert main(["view", str(npz)]) == 0
    ents = read_recording(tmp_path / "stand.rrd")
    assert "world/stand/markers/measured" in ents
    flight.save(tmp_path / "fly.npz")
    assert main(["view", str(tmp_path)]) == 0  # a plain folder of rollouts
    names = {k.split("/")[1] for k in read_recording(tmp_path / "view.rrd") if k.startswith("world/")}
    assert names == {"ground", "stand", "fly"}
    run = tmp_path / "run"
    (run / "reconstructions").mkdir(parents=True)
    for i, (name, r) in enumerate([("test_00", standing), ("test_01", flight), ("test_02", standing)]):
        f = r.save(run / "reconstructions" / f"{name}.npz")
        os.utime(f, (1000 + i, 1000 + i))
    lines = ['{"kind": "train", "iteration": 1, "loss": 9.5, "rmse_cm": 7.0, "failed": false}',
             '{"kind": "train", "iteration": 2, "loss": 8.5, "rmse_cm": 6.0, "failed": false}',
             '{"kind": "val", "iteration": 2, "epoch": 0, "val_rmse_cm": 6.5}',
             '{"kind": "train", "iteration": 3, "lo']  # torn by a crash mid-write
    (run / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    png = tmp_path / "s.png"
    assert main(["view", str(run), "--last", "2", "--png", str(png)]) == 0
    ents = read_recording(run / "view.rrd")
    names = {k.split("/")[1] for k in ents if k.startswith("world/")}
    assert names == {"ground", "test_01", "test_02"}
    loss = ents["training/train/loss"]
    np.testing.assert_array_equal(loss.times["iteration"], [1, 2])
    np.testing.assert_allclose(np.array(loss.columns["Scalars:scalars"]).ravel(), [9.5, 8.5])
    assert ents["training/val/val_rmse_cm"].times["iteration"].tolist() == [2]
    assert "training/train/failed" not in ents and "training/val/epoch" not in ents
    assert png.stat().st_size > 0
    captured = capsys.readouterr()
    assert "view.rrd" in captured.out and "skipped 1 unreadable line" in captured.err


def test_view_cli_trc_trial(tmp_path, standing):
    p = standing.markers.copy()
    p[..., 0] += 1.2 * standing.times()[:, None]  # walking pace, so the reader finds +X
    mask = np.ones(p.shape[:2], bool)
    mask[3:6, 0] = False
    p[~mask] = np.nan
    trc = write_trc(tmp_path / "walk.trc", Trial(marker_names=standing.marker_names, p_WM=p,
                                                 mask=mask, rate_hz=1 / standing.dt))
    assert main(["view", str(trc)]) == 0
    ents = read_recording(tmp_path / "walk.rrd")
    expected = read_trial(trc)  # what the CLI recorded: the reader's Trial, in the model frame
    pts = ents["world/walk/markers/measured"]
    assert len(pts.times["sim_time"]) == expected.num_frames == len(p)
    ok = np.isfinite(expected.p_WM).all(-1)
    np.testing.assert_allclose(np.concatenate(_positions(pts, "Points3D:positions")),
                               expected.p_WM[ok], atol=1e-6)
    np.testing.assert_allclose(expected.p_WM[ok], p[ok], atol=1e-6)  # a plain +X/+Z lab
    assert "LASI" not in pts.columns["Points3D:labels"][4]
    assert main(["view", str(trc), "--png", str(tmp_path / "x.png")]) == 2


@pytest.mark.parametrize("args, message", [
    (["view", "{tmp}/missing.npz"], "missing.npz: no such file"),
    (["view", "{tmp}/empty"], "not a run folder"),
    (["view", "{tmp}", "--last", "1"], "broken.npz: not a readable"),  # the newest .npz in it
    (["view", "{tmp}/notes.txt"], "cannot view a '.txt'"),
    (["view", "{tmp}/broken.npz"], "broken.npz: not a readable"),
    (["view", "{tmp}/stand.npz", "--out", "{tmp}/no/dir/x.rrd"], "does not exist"),
])
def test_view_cli_bad_paths_exit_2(tmp_path, standing, capsys, args, message):
    (tmp_path / "notes.txt").write_text("hello")
    (tmp_path / "empty").mkdir()
    standing.save(tmp_path / "stand.npz")
    (tmp_path / "broken.npz").write_bytes(b"PK garbage")
    os.utime(tmp_path / "stand.npz", (1000, 1000))
    assert main([a.format(tmp=tmp_path) for a in args]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_view_cli_process_exits_2_without_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "gaitdrake.cli.main", "view", str(tmp_path / "gone.c3d")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "gone.c3d: no such file" in proc.stderr and "Traceback" not in proc.stderr


def test_stick_figure_png(tmp_path, standing, skeleton):
    x = standing.x.copy()  # swing the left leg forward so it does not hide behind the right
    x[:, skeleton.layout.q_index("hip_flexion_l")] = 0.5
    stride = Rollout(x=x, u=standing.u, contact_force=standing.contact_force,
                     contact_point=standing.contact_point, markers=standing.markers,
                     dt=standing.dt, measured=standing.measured)
    out = stick_figure_png(tmp_path / "stick.png", stride, n_frames=5)
    assert out.stat().st_size > 0
    img = mpimg.imread(out)
    assert img.shape[:2] == (400, 5 * 200)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    right_side = ((r > 0.7) & (g < 0.3) & (b < 0.3)).sum()  # tab:red legs and arm
    left_side = ((b > 0.6) & (r < 0.3) & (g > 0.35) & (g < 0.6)).sum()  # tab:blue
    assert right_side > 5 * 100 and left_side > 5 * 100  # a stick figure in each of 5 panels
    with pytest.raises(DataError, match="n_frames"):
        stick_figure_png(tmp_path / "x.png", standing, n_frames=N_STEPS + 5)
    with pytest.raises(DataError, match=r"\.png"):
        stick_figure_png(tmp_path / "x.jpg", standing)


def test_trial_with_an_all_gap_marker_and_a_long_gap(tmp_path):
    """A subset trial: one marker never measured, and no marker at all for 0.1 s. The recording
    has every measured point and only those; the all-gap marker gets no point in any frame."""
    base = _trial()
    mask = base.mask.copy()
    mask[:, 2] = False  # RHEE in no frame
    mask[15:25] = False
    p = np.where(mask[..., None], base.p_WM, np.nan)
    trial = Trial(marker_names=base.marker_names, p_WM=p, mask=mask, rate_hz=100.0,
                  mass_kg=70.0, force_plates=base.force_plates, source="memory")
    ents = read_recording(record_trial(tmp_path / "gap.rrd", trial, name="gap"))
    pts = ents["world/gap/markers/measured"]
    assert len(pts.times["sim_time"]) == trial.num_frames
    labels = pts.columns["Points3D:labels"]
    assert all("RHEE" not in row for row in labels if row)
    assert [len(_positions(pts, "Points3D:positions")[k]) for k in (0, 11, 20)] == [2, 1, 0]
    np.testing.assert_allclose(np.concatenate(_positions(pts, "Points3D:positions")),
                               p[mask], atol=1e-6)

"""Subject calibration against known truths: the vectorised marker model equals the Drake plant
built from a calibrated Subject; a synthetic subject with known segment scales and marker offsets
is recovered; subject.toml round-trips and rejects bad files; on the real Plug-in-Gait subject,
calibrating on the static trial lowers the IK marker error of the walking trial."""

import json

import numpy as np
import pytest

from gaitdrake.body import segments
from gaitdrake.body.calibrate import Calibration, TreeModel, calibrate
from gaitdrake.body.ik import trial_ik
from gaitdrake.body.skeleton import MARKERS, MarkerKinematics, Subject, load, scaled_sdf
from gaitdrake.body.subject import read_subject, write_subject
from gaitdrake.cli.main import main
from gaitdrake.errors import DataError
from gaitdrake.io.mocap import read_trial
from gaitdrake.io.records import Trial

from real_data import REAL
BASE = Subject(1.6, 60.0)
# Segments with child joints (their scales move joint centres the markers see) and the markers on
# them; the foot and trunk have no child joint, so their scale and their markers' offsets are
# told apart only by the regulariser: the truth gives those markers no offset.
OBSERVED_MARKERS = [m for m in MARKERS if m[1:] not in ("HEE", "TOE") and
                    m not in ("C7", "T10", "CLAV", "STRN")]


def true_body(seed=0):
    rng = np.random.default_rng(seed)
    scales = dict(zip(segments.SCALE_NAMES, rng.uniform(0.9, 1.1, len(segments.SCALE_NAMES))))
    offsets = {m: (rng.uniform(-0.005, 0.005, 3) if m in OBSERVED_MARKERS else np.zeros(3))
               for m in MARKERS}
    return Calibration(scales, offsets, BASE.height_m, BASE.mass_kg)


def poses(sk, n, seed=1):
    """n poses: standing plus random joint angles and pelvis attitude, inside the limits."""
    rng = np.random.default_rng(seed)
    free = np.r_[np.ones(3), np.zeros(3), np.ones(15)]
    q = np.stack([sk.standing_q() + rng.normal(0.0, 0.25, 21) * free for _ in range(n)])
    return np.clip(q, *sk.q_limits())


def trial_of(sk, q):
    kin = MarkerKinematics(sk)
    p = np.stack([kin.positions(qk) for qk in q])
    return Trial(p_WM=p, marker_names=MARKERS, mask=np.ones(p.shape[:2], bool), rate_hz=100.0,
                 height_m=BASE.height_m, mass_kg=BASE.mass_kg)


def test_identity_body_gives_the_height_scaled_plant():
    """Scales of 1 and zero offsets rebuild the same markers, masses and inertias (the edit path
    of segments.apply is the identity there)."""
    ident = Subject(BASE.height_m, BASE.mass_kg,
                    segment_scales=tuple((n, 1.0) for n in segments.SCALE_NAMES),
                    marker_offsets=tuple((m, 0.0, 0.0, 0.0) for m in MARKERS))
    a, b = load(BASE), load(ident)
    q = poses(a, 3)
    ka, kb = MarkerKinematics(a), MarkerKinematics(b)
    for qk in q:
        np.testing.assert_allclose(kb.positions(qk, com=True), ka.positions(qk, com=True),
                                   atol=1e-12)
    for name in ("pelvis", "femur_l", "tibia_r", "calcn_l", "torso"):
        ba, bb = a.plant.GetBodyByName(name), b.plant.GetBodyByName(name)
        assert bb.default_mass() == pytest.approx(ba.default_mass(), rel=1e-12)
        np.testing.assert_allclose(bb.default_rotational_inertia().CopyToFullMatrix3(),
                                   ba.default_rotational_inertia().CopyToFullMatrix3(),
                                   rtol=1e-12, atol=1e-15)


def test_tree_model_matches_the_calibrated_plant():
    truth = true_body()
    sk = load(truth.subject)
    q = poses(sk, 4)
    kin = MarkerKinematics(sk)
    p_drake = np.stack([kin.positions(qk) for qk in q])
    p_model, _ = TreeModel(BASE).markers(q, np.array(list(truth.scales.values())),
                                         np.stack([truth.offsets[m] for m in MARKERS]))
    np.testing.assert_allclose(p_model, p_drake, atol=1e-12)


def test_calibrated_plant_keeps_the_subject_mass():
    sk = load(true_body().subject)
    ctx = sk.plant.CreateDefaultContext()
    assert sk.plant.CalcTotalMass(ctx) == pytest.approx(BASE.mass_kg, rel=1e-12)
    base = load(BASE).plant
    thigh = sk.plant.GetBodyByName("femur_l").default_mass()
    k = true_body().scales["thigh_l"]
    ref = base.GetBodyByName("femur_l").default_mass()
    # volume ∝ k³, then every segment renormalised to the same total: the ratio to the pelvis
    ratio = thigh / sk.plant.GetBodyByName("pelvis").default_mass()
    s = true_body().scales
    pelvis_volume = s["pelvis_height"] ** 2 * s["pelvis_width"]
    assert ratio == pytest.approx(ref / base.GetBodyByName("pelvis").default_mass()
                                  * k**3 / pelvis_volume, rel=1e-9)


@pytest.mark.parametrize("offset_weight, scale_weight", [(1e-2, 1e-4), (1e-4, 1e-6)])
def test_recovers_known_scales_and_offsets(offset_weight, scale_weight):
    """At the default regularisation (biased toward the nominal body: errors up to 1.5 % and
    1.9 mm here) and at a weak one (noise-free data needs no more)."""
    truth = true_body()
    sk = load(truth.subject)
    cal = calibrate(trial_of(sk, poses(sk, 8)), frames=8, floor=False,
                    offset_weight=offset_weight, scale_weight=scale_weight)
    for name, s in truth.scales.items():
        assert cal.scales[name] == pytest.approx(s, rel=0.02), name
    err_mm = {m: 1000 * np.abs(cal.offsets[m] - truth.offsets[m]).max() for m in MARKERS}
    assert max(err_mm.values()) < 2.0, err_mm
    assert cal.rmse_m < 1e-3
    if offset_weight < 1e-3:  # the parts the markers observe, to a quarter of the tolerance
        assert max(err_mm[m] for m in OBSERVED_MARKERS) < 0.5
        for name in ("pelvis_width", "pelvis_height", "thigh_l", "thigh_r", "shank_l", "shank_r"):
            assert cal.scales[name] == pytest.approx(truth.scales[name], rel=0.005), name


def test_subject_toml_round_trip(tmp_path):
    subject = true_body().subject
    write_subject(tmp_path / "s.toml", subject, "Vicon Plug-in-Gait", ["a.c3d"])
    back, meta = read_subject(tmp_path / "s.toml")
    assert back == subject
    assert meta == {"protocol": "Vicon Plug-in-Gait", "sources": ["a.c3d"]}
    assert scaled_sdf(back) == scaled_sdf(subject)


@pytest.mark.parametrize("text, message", [
    ("[subject]\nmass_kg = 60\n", "height_m is missing"),
    ("[subject]\nheight_m = 1.6\nmass_kg = 60\n[scales]\nneck = 1.0\n", "unknown segment scale"),
    ("[subject]\nheight_m = 1.6\nmass_kg = 60\n[scales]\nthigh_l = 1.6\n", "outside 0.7-1.3"),
    ("[subject]\nheight_m = 1.6\nmass_kg = 60\n[offsets_m]\nLASI = [0, 0]\n", "LASI"),
    ("[subject]\nheight_m = 1.6\nmass_kg = 60\n[offsets_m]\nLASI = [0, 0, 0.5]\n", "LASI"),
    ("[subject\n", "not a valid TOML subject file"),
])
def test_subject_toml_rejects_bad_files(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(DataError, match=message):
        read_subject(path)


@pytest.mark.skipif(not (REAL / "PiG_Motion-FlatFoot-Full.c3d").exists(),
                    reason="shared real trials not present")
def test_real_pig_static_calibration_lowers_walking_ik_error():
    static = read_trial(REAL / "PiG_Calibration-FlatFoot-Full.c3d")
    walk = read_trial(REAL / "PiG_Motion-FlatFoot-Full.c3d")
    before = trial_ik(walk).marker_rmse_m
    cal = calibrate(static)
    after = trial_ik(walk, load(cal.subject))
    assert before > 0.04  # the height-scaled model: 4.47 cm
    assert after.marker_rmse_m < 0.5 * before  # calibrated on the static trial: 0.87 cm
    assert after.converged[after.analysed].mean() > 0.95
    assert cal.floor_rms_m < 0.005  # the standing feet's contact spheres on the floor


@pytest.mark.skipif(not (REAL / "PiG_Calibration-FlatFoot-Full.c3d").exists(),
                    reason="shared real trials not present")
def test_cli_writes_a_subject_the_loader_reads(tmp_path, capsys):
    out = tmp_path / "subject.toml"
    rc = main(["calibrate", str(REAL / "PiG_Calibration-FlatFoot-Full.c3d"), "--out", str(out),
               "--walk-frames", "4", "--mass", "50"])
    assert rc == 0
    subject, meta = read_subject(out)
    assert subject.mass_kg == 50.0 and subject.height_m == pytest.approx(1.505)
    assert meta["protocol"].startswith("Vicon Plug-in-Gait")
    assert dict(subject.segment_scales).keys() == set(segments.SCALE_NAMES)
    assert str(out) in capsys.readouterr().out


@pytest.mark.skipif(not (REAL / "PiG_Motion-FlatFoot-Full.c3d").exists(),
                    reason="shared real trials not present")
def test_audit_on_the_calibrated_subject(tmp_path, capsys):
    """`gaitdrake audit --subject` uses the calibrated body: the walk's IK error falls from the
    height-and-mass skeleton's (~4.5 cm) to the calibrated one's (~0.8 cm, benchmarks/calibrate.py)."""
    out = tmp_path / "subject.toml"
    assert main(["calibrate", str(REAL / "PiG_Motion-FlatFoot-Full.c3d"), "--static",
                 str(REAL / "PiG_Calibration-FlatFoot-Full.c3d"), "--walk-frames", "4",
                 "--out", str(out)]) == 0
    capsys.readouterr()
    rmse = {}
    for how, extra in (("generic", []), ("calibrated", ["--subject", str(out)])):
        main(["audit", str(REAL / "PiG_Motion-FlatFoot-Full.c3d"), "--json", *extra])
        rmse[how] = json.loads(capsys.readouterr().out)[0]["ik_marker_rmse_cm"]
    assert rmse["generic"] > 3.5 and rmse["calibrated"] < 0.5 * rmse["generic"]


@pytest.mark.parametrize("argv, message", [
    (["calibrate", "missing.c3d", "--out", "s.toml"], "missing.c3d"),
    (["calibrate", "missing.c3d", "--out", "s.toml", "--frames", "0"], "--frames"),
])
def test_cli_bad_input_is_one_line_exit_2(tmp_path, capsys, argv, message):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1

"""Readers, writers, frames, mapping and treadmill conversion (gaitdrake.io.mocap, .c3d, .trc, .lencioni).

Reference trials are a compass-like gait made with the skeleton's own marker FK: the stance
ankle is held fixed in the world, so the stance foot really is stationary (what the treadmill
estimate relies on) and foot strikes are known exactly.
"""
from __future__ import annotations

import ezc3d
import numpy as np
import pytest
from ezc3d import ezc3d as swig
from scipy.io import savemat

from gaitdrake.io import mocap
from gaitdrake.io.c3d import write_c3d
from gaitdrake.io.trc import write_trc
from gaitdrake.data.inspect import inspect
from gaitdrake.errors import DataError
from gaitdrake.io.events import event_times, parse_event
from gaitdrake.io.lab import LabPlates
from gaitdrake.io.plates import to_model
from gaitdrake.io.protocols import builtin_protocols
from gaitdrake.io.records import ForcePlates, GaitEvent, Trial
from gaitdrake.body.skeleton import MARKERS, MarkerKinematics

STEP_S = 0.55
RATE = 100.0


def compass_walk(skeleton, frames: int = 300, rate: float = RATE, amp: float = 0.35):
    """-> (p_WM [T, 20, 3] (m), events): straight stance leg pivoting over a fixed ankle, the swing
    knee flexing for clearance; one step every STEP_S s, no double support."""
    mk = MarkerKinematics(skeleton)
    L = skeleton.layout
    q0 = skeleton.standing_q(0.0)
    ank = {"l": MARKERS.index("LANK"), "r": MARKERS.index("RANK")}
    out = np.empty((frames, len(MARKERS), 3))
    events, stance, anchor = [], None, None
    for k in range(frames):
        t = k / rate
        n, phi = divmod(t / STEP_S, 1.0)
        st = "l" if int(n) % 2 == 0 else "r"
        sw = "r" if st == "l" else "l"
        th = amp * np.cos(np.pi * phi)
        q = q0.copy()
        q[L.q_index(f"hip_flexion_{st}")] = th
        q[L.q_index(f"ankle_dorsiflexion_{st}")] = -th
        q[L.q_index(f"hip_flexion_{sw}")] = -th
        q[L.q_index(f"knee_flexion_{sw}")] = 0.6 * np.sin(np.pi * phi)
        q[L.q_index(f"ankle_dorsiflexion_{sw}")] = th
        p = mk.positions(q)
        if anchor is None:
            anchor = p[ank[st]].copy()
        elif st != stance:
            anchor = out[k - 1, ank[st]].copy()  # the new stance foot stays where it landed
            events += [GaitEvent(st, "foot_strike", t), GaitEvent(sw, "foot_off", t)]
        stance = st
        out[k] = p + (anchor - p[ank[st]])
    return out, tuple(events)


@pytest.fixture(scope="module")
def walk(skeleton):
    return compass_walk(skeleton)


def make_trial(p, events=(), mask=None, **kw) -> Trial:
    mask = np.isfinite(p).all(axis=2) if mask is None else mask
    p = np.where(mask[..., None], p, np.nan)
    return Trial(marker_names=kw.pop("names", MARKERS), p_WM=p, mask=mask, rate_hz=kw.pop("rate", RATE),
                 events=tuple(events), **kw)


def test_c3d_round_trip_mm_prefix_gaps_events(tmp_path, walk):
    p, events = walk
    mask = np.ones(p.shape[:2], bool)
    mask[40:55, MARKERS.index("RPSI")] = False
    mask[200:, MARKERS.index("LTOE")] = False
    tr = make_trial(p, events, mask, height_m=1.68, mass_kg=61.5, subject="Ann")
    f = write_c3d(tmp_path / "a.c3d", tr, subject_prefix="Ann", first_frame=251)

    c = ezc3d.c3d(str(f))
    assert c["parameters"]["POINT"]["UNITS"]["value"] == ["mm"]
    assert c["parameters"]["POINT"]["LABELS"]["value"][0] == "Ann:LASI"
    raw = c["data"]["points"]
    j = MARKERS.index("LASI")
    np.testing.assert_allclose(raw[:3, j, 7], p[7, j] * 1000.0, atol=1e-3)
    assert c["data"]["meta_points"]["residuals"][0, MARKERS.index("RPSI"), 45] == -1

    back = mocap.read_trial(f)
    assert back.marker_names == MARKERS
    np.testing.assert_array_equal(back.mask, mask)
    np.testing.assert_allclose(back.p_WM[mask], p[mask], atol=1e-6)  # float32 mm storage
    assert np.isnan(back.p_WM[~mask]).all()
    assert back.height_m == pytest.approx(1.68) and back.mass_kg == pytest.approx(61.5)
    assert back.subject == "Ann"
    assert [(e.side, e.kind) for e in back.events] == [(e.side, e.kind) for e in events]
    np.testing.assert_allclose([e.time_s for e in back.events], [e.time_s for e in events], atol=1e-5)
    assert any("RPSI 15" in n and "LTOE 100" in n for n in back.notes)
    assert any("units: mm -> m" in n for n in back.notes)


def test_c3d_metres_file_reads_identically(tmp_path, walk):
    p, _ = walk
    tr = make_trial(p)
    a = mocap.read_trial(write_c3d(tmp_path / "mm.c3d", tr, units="mm"))
    b = mocap.read_trial(write_c3d(tmp_path / "m.c3d", tr, units="m"))
    np.testing.assert_allclose(a.p_WM, b.p_WM, atol=1e-6)
    np.testing.assert_allclose(b.p_WM, p, atol=1e-6)
    assert any("units: m in the file, no conversion" in n for n in b.notes)


def raw_c3d(path, labels, xyz_mm, rate=RATE, params=(), analogs=None, analog_rate=None,
            analog_params=None, int_params=()):
    """A C3D written directly with ezc3d (independent of gaitdrake's writer).

    xyz_mm: [T, N, 3]; params: (group, name, value) triples (ezc3d stores numbers as FLOAT);
    int_params: (group, name, value) triples stored as INT, as the C3D spec types them;
    analogs: [A, Ta] physical values.
    """

    c = ezc3d.c3d()
    T, N, _ = xyz_mm.shape
    pts = np.ones((4, N, T))
    pts[:3] = np.transpose(np.nan_to_num(xyz_mm), (2, 1, 0))
    c["parameters"]["POINT"]["RATE"]["value"] = [rate]
    c["parameters"]["POINT"]["LABELS"]["value"] = list(labels)
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    c["data"]["points"] = pts
    if analogs is not None:
        c["parameters"]["ANALOG"]["RATE"]["value"] = [analog_rate]
        for k, v in (analog_params or {}).items():
            c["parameters"]["ANALOG"][k]["value"] = v
        c["data"]["analogs"] = analogs[None]
    for g, n, v in params:
        c.add_parameter(g, n, v)
    for g, n, v in int_params:
        a = np.asarray(v, dtype=np.int64)
        prm = swig.Parameter(n, "")
        prm.set(swig.VecInt([int(x) for x in a.reshape(-1, order="F")]), list(a.shape))
        c["parameters"].add_parameter(g, prm)
    c.write(str(path))
    return path


@pytest.mark.parametrize("channels", ["reaction", "action"])
def test_force_plate_grf_cop_free_moment_by_hand(tmp_path, walk, channels):
    """A rotated type-2 plate (x along lab +Y, y along lab +X, z down), origin offset (5, -3, -40) mm.

    The subject pushes on the plate with F = (30, -50, 700) N (plate axes) at (40, -25) mm from the
    surface centre with free moment Tz = 2 N m. Vicon-style channels hold the reaction -F, -M
    ("reaction"); other systems store F, M ("action"), which the gravity check must catch. Hand
    results either way, model frame = lab frame here:
    force on the body = -(F in lab) = -(-50, 30, -700) = (50, -30, 700) N;
    COP = centre (800, 100, 0) mm + 40 mm along lab Y - 25 mm along lab X = (0.775, 0.140, 0) m;
    free moment on the body about +Z: the plate sees +2 N m about its z = lab -Z, so +2 N m.
    """
    p, _ = walk
    ratio = 10
    Ta = p.shape[0] * ratio
    F = np.tile([30.0, -50.0, 700.0], (Ta, 1))
    F[:50, 2] = 10.0  # unloaded: COP undefined below 20 N
    o = np.array([5.0, -3.0, -40.0])
    r = np.array([40.0, -25.0, 0.0]) + o  # application point from the sensor origin (mm)
    Mnmm = np.cross(r, F) + np.array([0.0, 0.0, 2000.0])
    centre = np.array([800.0, 100.0, 0.0])
    ex, ey = np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])  # plate x, y in the lab
    corners = np.stack([centre + sx * 300 * ex + sy * 200 * ey
                        for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))], axis=1)  # [3, 4]
    sign = -1.0 if channels == "reaction" else 1.0
    analog = sign * np.concatenate([F.T, Mnmm.T])  # [6, Ta]
    f = raw_c3d(tmp_path / "fp.c3d", MARKERS, p * 1000.0, analogs=analog, analog_rate=RATE * ratio,
                analog_params={"LABELS": ["Fx1", "Fy1", "Fz1", "Mx1", "My1", "Mz1"],
                               "SCALE": [1.0, 2.0, 0.5, 1.0, 1.0, 4.0],
                               "UNITS": ["N", "N", "N", "Nmm", "Nmm", "Nmm"]},
                params=[("FORCE_PLATFORM", "USED", 1), ("FORCE_PLATFORM", "TYPE", [2]),
                        ("FORCE_PLATFORM", "CORNERS", corners[:, :, None]),
                        ("FORCE_PLATFORM", "ORIGIN", o[:, None]),
                        ("FORCE_PLATFORM", "CHANNEL", np.arange(1.0, 7.0)[:, None])])
    tr = mocap.read_trial(f)
    fp = tr.force_plates
    assert fp.rate_hz == RATE * ratio and fp.grf.shape == (1, Ta, 3)
    np.testing.assert_allclose(fp.grf[0, 100], [50.0, -30.0, 700.0], atol=1e-3)
    np.testing.assert_allclose(fp.cop[0, 100], [0.775, 0.140, 0.0], atol=1e-6)
    np.testing.assert_allclose(fp.free_moment[0, 100], 2.0, atol=1e-5)
    assert np.isnan(fp.cop[0, :50]).all() and np.isfinite(fp.cop[0, 50:]).all()
    assert not fp.loaded[0, :50].any() and fp.loaded[0, 50:].all()
    np.testing.assert_array_equal(fp.grf[0, :50], 0.0)  # unloaded samples: no force
    notes = " | ".join(tr.notes)
    assert ("force and free moment reversed" in notes) == (channels == "action")
    assert ("read as the force on the body" in notes) == (channels == "reaction")


def test_force_plate_writer_round_trip(tmp_path, walk):
    p, _ = walk
    rng = np.random.default_rng(3)
    Ta = p.shape[0] * 10
    grf = np.column_stack([rng.normal(0, 40, Ta), rng.normal(0, 20, Ta), rng.uniform(300, 900, Ta)])
    cop = np.column_stack([rng.uniform(0.5, 0.9, Ta), rng.uniform(-0.1, 0.2, Ta), np.zeros(Ta)])
    grf[:30] = [0.0, 0.0, 5.0]
    cop[:30] = np.nan
    free = rng.normal(0, 3, Ta)
    free[:30] = 0.0
    plates = ForcePlates(grf=grf[None], cop=cop[None], free_moment=free[None], rate_hz=1000.0)
    tr = make_trial(p, force_plates=plates)
    f = write_c3d(tmp_path / "w.c3d", tr)
    back = mocap.read_trial(f).force_plates
    ref = ezc3d.c3d(str(f), extract_forceplat_data=True)["data"]["platform"][0]
    np.testing.assert_allclose(ref["force"].T[30:], grf[30:], atol=1e-3)  # Vicon's sign convention
    np.testing.assert_allclose(ref["center_of_pressure"].T[30:] / 1000.0, cop[30:], atol=1e-5)
    np.testing.assert_allclose(ref["Tz"][2, 30:] / 1000.0, free[30:], atol=1e-3)
    np.testing.assert_allclose(back.grf[0, 30:], grf[30:], atol=1e-3)
    np.testing.assert_array_equal(back.grf[0, :30], 0.0)  # 5 N: unloaded
    np.testing.assert_allclose(back.cop[0, 30:], cop[30:], atol=1e-5)
    assert np.isnan(back.cop[0, :30]).all()
    np.testing.assert_allclose(back.free_moment[0, 30:], free[30:], atol=1e-3)


def lab_trial(p, R_LM, events=()):
    """Model-frame markers -> the same motion in a lab whose axes are R_LM (p_lab = R_LM p)."""
    return make_trial(p @ R_LM.T, events)


Y_UP_WALK_MINUS_Z = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])


def test_axes_detected_in_y_up_lab(tmp_path, walk):
    p, _ = walk
    assert np.isclose(np.linalg.det(Y_UP_WALK_MINUS_Z), 1.0)
    f = write_trc(tmp_path / "yup.trc", lab_trial(p, Y_UP_WALK_MINUS_Z))
    tr = mocap.read_trial(f)
    np.testing.assert_allclose(tr.p_WM, p, atol=2e-6)
    assert any("vertical axis: lab +Y (detected)" in n for n in tr.notes)
    assert any("walking direction: lab -Z (detected)" in n for n in tr.notes)
    given = mocap.read_trial(f, vertical="+Y", forward="-Z")
    np.testing.assert_allclose(given.p_WM, tr.p_WM, atol=1e-12)
    wrong = mocap.read_trial(f, vertical="+Y", forward="+Z")  # told backwards: X flips with Y
    np.testing.assert_allclose(wrong.p_WM[..., 0], -p[..., 0], atol=2e-6)
    np.testing.assert_allclose(wrong.p_WM[..., 1], -p[..., 1], atol=2e-6)


def test_diagonal_walkway_is_not_snapped(tmp_path, walk):
    p, _ = walk
    a = np.radians(30.0)
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    tr = mocap.read_trial(write_c3d(tmp_path / "d.c3d", lab_trial(p, Rz)))
    np.testing.assert_allclose(tr.p_WM, p, atol=1e-5)


@pytest.mark.parametrize("R_LM", [np.eye(3), np.diag([-1.0, -1.0, 1.0])], ids=["+X", "-X"])
def test_treadmill_conversion(tmp_path, walk, R_LM):
    p, events = walk
    belt = 1.1
    t = np.arange(p.shape[0]) / RATE
    on_belt = p.copy()
    on_belt[..., 0] -= belt * t[:, None]  # what a lab sees when the ground moves backwards
    f = write_c3d(tmp_path / "tm.c3d", lab_trial(on_belt, R_LM, events))
    est = mocap.read_trial(f)
    info = inspect(f)
    assert info["treadmill"]["detected"] and info["treadmill"]["belt_speed_source"] == "estimated"
    assert info["treadmill"]["belt_speed_m_s"] == pytest.approx(belt, abs=2e-3)
    np.testing.assert_allclose(est.p_WM[..., 1:], p[..., 1:], atol=1e-5)
    np.testing.assert_allclose(est.p_WM[..., 0], p[..., 0], atol=2e-3 * t[-1] + 1e-5)
    given = mocap.read_trial(f, belt_speed=belt)
    np.testing.assert_allclose(given.p_WM, p, atol=1e-5)
    assert any("belt speed given" in n for n in given.notes)
    over = mocap.read_trial(f, treadmill=False)
    assert not any("treadmill" in n for n in over.notes)
    with pytest.raises(DataError, match=r"tm\.c3d: belt speed -1\.0 m/s must be in"):
        mocap.read_trial(f, belt_speed=-1.0)


def test_treadmill_belt_speed_estimate_with_marker_noise(tmp_path, skeleton):
    p, _ = compass_walk(skeleton, frames=600)
    belt = 1.05  # = the gait's own speed: the subject stays on the belt
    t = np.arange(p.shape[0]) / RATE
    lab = p - belt * t[:, None, None] * np.array([1.0, 0.0, 0.0])
    lab = lab + np.random.default_rng(7).normal(0.0, 1e-3, lab.shape)  # 1 mm marker noise
    info = inspect(write_c3d(tmp_path / "n.c3d", make_trial(lab)))
    assert info["treadmill"]["detected"] and info["axes"]["forward"] == "+X"
    assert info["treadmill"]["belt_speed_m_s"] == pytest.approx(belt, rel=0.01)


def test_static_trial_is_not_a_treadmill(tmp_path, skeleton):
    p0 = MarkerKinematics(skeleton).positions(skeleton.standing_q())
    p = np.repeat(p0[None], 100, axis=0) + np.random.default_rng(0).normal(0, 5e-4, (100, 20, 3))
    info = inspect(write_c3d(tmp_path / "static.c3d", make_trial(p)))
    assert info["treadmill"] == {"detected": False, "belt_speed_m_s": None, "belt_speed_source": None}
    assert any("static trial" in n for n in info["notes"])


def test_non_marker_channels_excluded_and_counted(tmp_path, walk):
    p, _ = walk
    extra = ["Ann:LKneeAngles", "Ann:LHipMoment", "Ann:PELO", "Ann:LHJC", "*12", "Ann:LMED",
             "Ann:LGRF"]
    labels = [f"Ann:{m}" for m in MARKERS] + extra
    xyz = np.concatenate([p, np.full((p.shape[0], len(extra), 3), 100.0 / 1000.0)], axis=1) * 1000
    f = raw_c3d(tmp_path / "x.c3d", labels, xyz,
                params=[("POINT", "ANGLES", ["Ann:LKneeAngles"]), ("POINT", "FORCES", ["Ann:LGRF"])])
    tr = mocap.read_trial(f)
    assert tr.marker_names == MARKERS
    info = inspect(f)
    assert info["excluded_channels"] == {"angles": 1, "moments": 1, "virtual": 2, "unlabelled": 1,
                                         "forces": 1}
    assert info["extra_markers"] == ["Ann:LMED"]


def test_toml_mapping_required_and_errors(tmp_path, walk):
    p, _ = walk
    labels = [f"X_{m.lower()}" for m in MARKERS]
    f = raw_c3d(tmp_path / "other.c3d", labels, p * 1000.0)
    with pytest.raises(DataError, match=r"other\.c3d: no marker maps.*X_lasi"):
        mocap.read_trial(f)
    toml = tmp_path / "map.toml"
    toml.write_text("[markers]\n" + "".join(f'{m} = ["nope", "x_{m}"]\n' for m in MARKERS[:12]))
    tr = mocap.read_trial(f, mapping=toml)
    assert tr.marker_names == MARKERS[:12]
    np.testing.assert_allclose(tr.p_WM, p[:, :12], atol=1e-6)
    with pytest.raises(DataError, match="required marker.*LHEE RHEE C7"):
        mocap.read_trial(f, mapping=toml, required=("LASI", "LHEE", "RHEE", "C7"))
    bad = tmp_path / "bad.toml"
    bad.write_text('LFOO = "x"\n')
    with pytest.raises(DataError, match=r"bad\.toml: 'LFOO' is not a model marker"):
        mocap.read_trial(f, mapping=bad)
    assert mocap.default_mapping() == {m: [m] for m in MARKERS}


def test_all_gap_marker_is_masked_and_reported(tmp_path, walk):
    p, _ = walk
    mask = np.ones(p.shape[:2], bool)
    mask[:, MARKERS.index("T10")] = False
    f = write_c3d(tmp_path / "g.c3d", make_trial(p, mask=mask))
    info = inspect(f)
    assert info["all_gap_markers"] == ["T10"] and info["gaps"]["T10"] == 1.0
    assert "T10" in info["markers"]
    with pytest.raises(DataError, match=r"g\.c3d: required marker\(s\) missing: T10.*never measured"):
        mocap.read_trial(f, required=("T10",))


def test_trc_round_trip_and_gaps(tmp_path, walk):
    p, _ = walk
    mask = np.ones(p.shape[:2], bool)
    mask[5:9, 0] = False
    mask[-3:, -1] = False  # trailing blank fields at the end of a row
    tr = make_trial(p, mask=mask)
    for units in ("mm", "m"):
        f = write_trc(tmp_path / f"a_{units}.trc", tr, units=units)
        back = mocap.read_trial(f)
        np.testing.assert_array_equal(back.mask, mask)
        np.testing.assert_allclose(back.p_WM[mask], p[mask], atol=1e-8)
    text = (tmp_path / "a_mm.trc").read_text().splitlines()
    assert text[2].split("\t")[4] == "mm" and text[3].startswith("Frame#\tTime\tLASI\t\t\tRASI")
    text[2] = text[2].replace("100\t100", "100\t200", 1)  # camera at 200 Hz, data at 100 Hz
    (tmp_path / "cam.trc").write_text("\n".join(text) + "\n")
    assert any("CameraRate 200 Hz differs from DataRate 100 Hz" in n
               for n in mocap.read_trial(tmp_path / "cam.trc").notes)


def test_trc_rate_inconsistent_with_time(tmp_path, walk):
    p, _ = walk
    f = write_trc(tmp_path / "r.trc", make_trial(p[:20]))
    lines = f.read_text().splitlines()
    lines[2] = lines[2].replace("100\t100", "120\t120", 1)
    f.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"r\.trc: header field DataRate 120 Hz is inconsistent "
                                        r"with the Time column.*100 Hz"):
        mocap.read_trial(f)


LAMB_CENTRAL = ["C7", "IJ", "PX", "SACR", "L5"]
LAMB_SIDED = ["ACR", "ASIS", "PSIS", "GT", "THIGH", "LE", "FH", "TT", "LM", "HEEL", "MT5", "MT1"]
LAMB_TO_PIG = {"C7": "C7", "IJ": "CLAV", "PX": "STRN", "ASIS": "ASI", "PSIS": "PSI", "THIGH": "THI",
               "LE": "KNE", "LM": "ANK", "HEEL": "HEE", "MT5": "TOE"}


def lencioni_mat(path, p_lab_mm, *, lower=False, transpose_third=False, drop=None):
    """A SubjectN.mat in the documented layout: s.Data(k) {Task, Marker 87 x N, Foot, cadence},
    s.MarkerVarName (29 LAMB names, side suffix _RX/_LX), s.KinFreq, s.Anthropometry (cm, kg)."""

    names = LAMB_CENTRAL + [f"{n}_{s}" for n in LAMB_SIDED for s in ("RX", "LX")]
    assert len(names) == 29
    T = p_lab_mm.shape[0]
    cols = []
    for n in names:
        base, _, side = n.partition("_")
        pig = LAMB_TO_PIG.get(base)
        if pig is None:
            cols.append(np.full((T, 3), 321.0))  # a landmark the model does not have
        else:
            full = pig if not side else ("L" if side == "LX" else "R") + pig
            cols.append(p_lab_mm[:, MARKERS.index(full)])
    marker = np.stack(cols, axis=1).reshape(T, 87).T  # rows: x y z of marker 1, then 2, ...
    f = (lambda k: k.lower()) if lower else (lambda k: k)
    dt = [(f(k), "O") for k in ("Task", "Marker", "Foot", "cadence")]
    data = np.empty((3,), dtype=dt)
    for i, (task, m) in enumerate((("Walking", marker), ("ToeWalking", marker),
                                   ("Walking", marker.T if transpose_third else marker))):
        data[i] = (task, m, "Right", 104.0)
    s = {f("Data"): data, f("MarkerVarName"): np.array(names, dtype=object), f("KinFreq"): 100.0,
         "Anthropometry": {"Height": 172.0, "Weight": 70.0}}
    for k in drop or ():
        s.pop(k)
    savemat(str(path), {"s": s})
    return path


def test_lencioni_walking_trials_lamb_mapping(tmp_path, walk):
    p, _ = walk
    f = lencioni_mat(tmp_path / "Subject7.mat", (p @ Y_UP_WALK_MINUS_Z.T) * 1000.0,
                     transpose_third=True)
    trials = mocap.read_trials(f)
    assert [t.source.rsplit("#", 1)[1] for t in trials] == ["Data(1)", "Data(3)"]
    mapped = ("C7", "CLAV", "STRN", "RASI", "LASI", "RPSI", "LPSI", "RTHI", "LTHI", "RKNE", "LKNE",
              "RANK", "LANK", "RHEE", "LHEE", "RTOE", "LTOE")
    for tr in trials:
        assert tr.marker_names == mapped
        np.testing.assert_allclose(tr.p_WM, p[:, [MARKERS.index(m) for m in mapped]], atol=1e-9)
        assert tr.height_m == pytest.approx(1.72) and tr.mass_kg == pytest.approx(70.0)
        assert tr.subject == "Subject7" and tr.rate_hz == 100.0
        assert [(e.side, e.kind, e.time_s) for e in tr.events] == [
            ("r", "foot_strike", 0.0), ("r", "foot_strike", (p.shape[0] - 1) / 100.0)]
        notes = " | ".join(tr.notes)
        assert "approximate mapping: RTOE from MT5_RX" in notes
        assert "mm inferred" in notes and "SACR" in notes and "GT_RX" in notes


def test_lencioni_tolerant_case_and_explicit_errors(tmp_path, walk):
    p, _ = walk
    ok = lencioni_mat(tmp_path / "Subject1.mat", p * 1000.0, lower=True)
    assert len(mocap.read_trials(ok)) == 2
    bad = lencioni_mat(tmp_path / "Subject2.mat", p * 1000.0, drop=("MarkerVarName",))
    with pytest.raises(DataError, match=r"Subject2\.mat: field s\.MarkerVarName missing"):
        mocap.read_trials(bad)
    bad = lencioni_mat(tmp_path / "Subject3.mat", p * 1000.0, drop=("KinFreq",))
    with pytest.raises(DataError, match=r"Subject3\.mat: field s\.KinFreq missing"):
        mocap.read_trials(bad)
    with pytest.raises(DataError, match=r"read_trial reads one \.c3d or \.trc"):
        mocap.read_trial(ok)


def test_read_trials_directory_sorted(tmp_path, walk):
    p, _ = walk
    tr = make_trial(p[:50])
    write_trc(tmp_path / "b.trc", tr)
    write_c3d(tmp_path / "a.c3d", tr)
    (tmp_path / "readme.txt").write_text("not data")
    got = mocap.read_trials(tmp_path)
    assert [t.source.rsplit("/", 1)[1] for t in got] == ["a.c3d", "b.trc"]


def test_c3d_event_group_parsing(tmp_path, walk):
    """EVENT:TIMES are [minutes, seconds] from the capture start; the trial starts at
    TRIAL:ACTUAL_START_FIELD = frame 61 (1-based) = 0.6 s at 100 Hz."""
    p, _ = walk

    f = raw_c3d(tmp_path / "ev.c3d", MARKERS, p * 1000.0,
                params=[("TRIAL", "ACTUAL_START_FIELD", [61.0, 0.0])])
    c = ezc3d.c3d(str(f))
    for (m, s), ctx, lab in [((0, 0.85), "Left", "Foot Strike"), ((0, 1.20), "Right", "Foot Off"),
                             ((1, 0.5), "Right", "Foot Strike"), ((0, 0.9), "General", "Foot Strike"),
                             ((0, 1.0), "Left", "Event"), ((0, 0.1), "Left", "Foot Off")]:
        c.add_event([m, s], context=ctx, label=lab)
    c.write(str(f))
    tr = mocap.read_trial(f)
    assert [(e.side, e.kind) for e in tr.events] == [("l", "foot_strike"), ("r", "foot_off")]
    np.testing.assert_allclose([e.time_s for e in tr.events], [0.25, 0.60], atol=1e-6)
    notes = " | ".join(tr.notes)
    assert "2 event(s) that are not left/right foot strike/off ignored: General Foot Strike, " \
           "Left Event" in notes
    assert "2 event(s) outside the trial's frames ignored" in notes  # 60.5 s and before the start


def test_type4_plate_calibration_matrix(tmp_path, walk):
    """Type 4 = type 2 after F = CAL_MATRIX @ raw. Raw channels are the hand-test signals passed
    through the inverse of a random calibration; ezc3d's own plate code is a second reference."""

    p, _ = walk
    p = p[:20]
    Ta = 200
    F = np.tile([30.0, -50.0, 700.0], (Ta, 1))
    o = np.array([5.0, -3.0, -40.0])
    M = np.cross(np.array([40.0, -25.0, 0.0]) + o, F) + np.array([0.0, 0.0, 2000.0])
    C = 2.0 * np.eye(6) + np.random.default_rng(0).normal(0.0, 0.1, (6, 6))
    raw = np.linalg.solve(C, np.concatenate([F.T, M.T]))
    centre = np.array([800.0, 100.0, 0.0])
    corners = np.stack([centre + sx * 300 * np.array([0, 1.0, 0]) + sy * 200 * np.array([1.0, 0, 0])
                        for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))], axis=1)
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [RATE]
    c["parameters"]["POINT"]["LABELS"]["value"] = list(MARKERS)
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    pts = np.ones((4, 20, 20))
    pts[:3] = np.transpose(p * 1000.0, (2, 1, 0))
    c["data"]["points"] = pts
    c["parameters"]["ANALOG"]["RATE"]["value"] = [1000.0]
    c["parameters"]["ANALOG"]["LABELS"]["value"] = [f"C{i}" for i in range(6)]
    c["parameters"]["ANALOG"]["SCALE"]["value"] = [1.0] * 6
    c["parameters"]["ANALOG"]["UNITS"]["value"] = ["N"] * 3 + ["Nmm"] * 3
    c["data"]["analogs"] = raw[None]
    for name, v in (("USED", [1]), ("TYPE", [4]), ("ZERO", [1, 0]), ("CHANNEL", np.arange(1, 7)[:, None])):
        a = np.asarray(v, dtype=np.int64)
        prm = swig.Parameter(name, "")
        prm.set(swig.VecInt([int(x) for x in a.reshape(-1, order="F")]), list(a.shape))
        c["parameters"].add_parameter("FORCE_PLATFORM", prm)
    c.add_parameter("FORCE_PLATFORM", "CORNERS", corners[:, :, None])
    c.add_parameter("FORCE_PLATFORM", "ORIGIN", o[:, None])
    c.add_parameter("FORCE_PLATFORM", "CAL_MATRIX", C[:, :, None])
    f = str(tmp_path / "t4.c3d")
    c.write(f)
    fp = mocap.read_trial(f, treadmill=False).force_plates
    np.testing.assert_allclose(fp.grf[0, 50], [50.0, -30.0, 700.0], atol=1e-3)
    np.testing.assert_allclose(fp.cop[0, 50], [0.775, 0.140, 0.0], atol=1e-6)
    np.testing.assert_allclose(fp.free_moment[0, 50], 2.0, atol=1e-4)
    ref = ezc3d.c3d(f, extract_forceplat_data=True)["data"]["platform"][0]
    np.testing.assert_allclose(fp.grf[0], -ref["force"].T, atol=1e-3)
    np.testing.assert_allclose(fp.cop[0], ref["center_of_pressure"].T / 1000.0, atol=1e-6)


# ----------------------------------------------------------------------------- what real files do


def test_event_labels_synonyms_and_sides():
    """Sides from CONTEXTS or, without them, from the label; the synonyms labs use."""
    cases = {("", "LHS"): ("l", "foot_strike"), ("", "RTO"): ("r", "foot_off"),
             ("", "Left Foot Strike"): ("l", "foot_strike"), ("", "FS_R"): ("r", "foot_strike"),
             ("Left", "Foot Strike1"): ("l", "foot_strike"), ("Right", "Foot Strike 2"): ("r", "foot_strike"),
             ("Right", "Heel Strike"): ("r", "foot_strike"), ("L", "IC"): ("l", "foot_strike"),
             ("Left", "Toe Off"): ("l", "foot_off"), ("", "R_FO"): ("r", "foot_off"),
             ("General", "Foot Strike"): (None, "foot_strike"), ("Left", "Event"): ("l", None),
             ("", "Right-HS"): ("r", "foot_strike"), ("", "LTO"): ("l", "foot_off")}
    for (ctx, label), want in cases.items():
        assert parse_event(ctx, label) == want, (ctx, label)


def test_event_times_flattened_and_transposed():
    """ezc3d may hand EVENT:TIMES back flattened (minutes, seconds, minutes, seconds, ...)."""
    want = [0.5, 61.25, 2.0]
    for times in ([0, 0.5, 1, 1.25, 0, 2.0], [[0, 1, 0], [0.5, 1.25, 2.0]],
                  [[0, 0.5], [1, 1.25], [0, 2.0]]):
        np.testing.assert_allclose(event_times(times, 3), want)
    assert event_times([0, 0.5], 3) is None


def _event_c3d(path, p, labels, seconds, contexts=None, start_frame=1):
    params = [("EVENT", "LABELS", list(labels)),
              ("EVENT", "TIMES", np.array([np.zeros(len(seconds)), seconds]))]
    if contexts is not None:
        params.append(("EVENT", "CONTEXTS", list(contexts)))
    return raw_c3d(path, MARKERS, p * 1000.0, params=params,
                   int_params=[("EVENT", "USED", [len(labels)]),
                               ("TRIAL", "ACTUAL_START_FIELD", [start_frame, 0])])


def test_events_without_contexts_side_from_label(tmp_path, walk):
    """A Qualisys-style EVENT group: LABELS LHS/RHS/LTO/RTO, TIMES, no CONTEXTS."""
    p, _ = walk
    f = _event_c3d(tmp_path / "q.c3d", p, ["LHS", "RHS", "LTO", "RTO", "LHS"],
                   [0.40, 0.95, 0.62, 1.18, 1.50])
    tr = mocap.read_trial(f)
    assert [(e.side, e.kind, e.time_s) for e in tr.events] == [
        ("l", "foot_strike", 0.4), ("l", "foot_off", 0.62), ("r", "foot_strike", 0.95),
        ("r", "foot_off", 1.18), ("l", "foot_strike", 1.5)]
    assert any("EVENT: no CONTEXTS" in n for n in tr.notes)


def test_event_times_relative_to_the_first_frame(tmp_path, walk):
    """The trial starts at capture frame 201 (2.0 s); events written as times from the first
    frame would all fall before the start as capture times: read as relative, with a note."""
    p, _ = walk
    f = _event_c3d(tmp_path / "rel.c3d", p, ["Foot Strike", "Foot Off", "Foot Strike"],
                   [0.30, 0.85, 1.40], contexts=["Right", "Left", "Left"], start_frame=201)
    tr = mocap.read_trial(f)
    np.testing.assert_allclose([e.time_s for e in tr.events], [0.30, 0.85, 1.40])
    assert any("times read as relative to the first frame" in n for n in tr.notes)
    g = _event_c3d(tmp_path / "abs.c3d", p, ["Foot Strike", "Foot Off"], [2.30, 2.85],
                   contexts=["Right", "Left"], start_frame=201)
    np.testing.assert_allclose([e.time_s for e in mocap.read_trial(g).events], [0.30, 0.85])


def test_duplicate_label_keeps_the_channel_with_data(tmp_path, walk):
    """Motion Analysis style: LKNE twice, one channel empty; also an empty unused channel."""
    p, _ = walk
    k = MARKERS.index("LKNE")
    xyz = np.concatenate([p, np.zeros((p.shape[0], 2, 3))], axis=1) * 1000.0
    labels = list(MARKERS) + ["LKNE", "EXTRA1"]
    xyz_dup = xyz.copy()
    xyz_dup[:, [k, len(MARKERS)]] = xyz[:, [len(MARKERS), k]]  # the data on the second channel
    for name, data in (("first.c3d", xyz), ("second.c3d", xyz_dup)):
        tr = mocap.read_trial(raw_c3d(tmp_path / name, labels, data))
        np.testing.assert_allclose(tr.p_WM[:, tr.marker_names.index("LKNE")], p[:, k], atol=1e-6)
        notes = " | ".join(tr.notes)
        assert "duplicate label LKNE" in notes and "kept channel" in notes
        assert "empty marker channel(s) (no valid frame), ignored: EXTRA1" in notes
    both = xyz.copy()
    both[:, len(MARKERS)] = xyz[:, k] + 5.0
    two = raw_c3d(tmp_path / "two.c3d", list(MARKERS) + ["Bob:LKNE", "EXTRA1"], both)
    with pytest.raises(DataError, match=r"two\.c3d: marker LKNE matches 2 channels with data"):
        mocap.read_trial(two)


def test_pig_with_sacr_derives_psis(tmp_path, walk):
    """SACR (the PSIS midpoint) instead of LPSI/RPSI: the model's PSIS are derived from it and
    the ASIS line; on markers made by the model's own FK they land on the true PSIS."""
    p, _ = walk
    li, ri = MARKERS.index("LPSI"), MARKERS.index("RPSI")
    keep = [i for i in range(len(MARKERS)) if i not in (li, ri)]
    sacr = 0.5 * (p[:, li] + p[:, ri])
    xyz = np.concatenate([p[:, keep], sacr[:, None]], axis=1) * 1000.0
    f = raw_c3d(tmp_path / "sacr.c3d", [MARKERS[i] for i in keep] + ["SACR"], xyz)
    tr, conv = mocap.convert_all(f)[0]
    assert conv.protocol == "plug-in-gait" and conv.derived == ("LPSI", "RPSI")
    assert set(tr.marker_names) == set(MARKERS) and conv.missing_markers == ()
    for m, i in (("LPSI", li), ("RPSI", ri)):
        np.testing.assert_allclose(tr.p_WM[:, tr.marker_names.index(m)], p[:, i], atol=5e-4)
    info = inspect(f)
    assert set(info["protocol"]["derived"]) == {"LPSI", "RPSI"}
    assert "SACR" in info["protocol"]["derived"]["LPSI"]


def test_protocol_psis_ratio_is_the_models(skeleton):
    """Every table's psis_separation_per_asis is the model's PSIS/ASIS separation ratio."""
    mk = MarkerKinematics(skeleton)
    p = mk.positions(skeleton.standing_q(0.0))
    sep = {m: p[MARKERS.index("L" + m)] - p[MARKERS.index("R" + m)] for m in ("ASI", "PSI")}
    ratio = np.linalg.norm(sep["PSI"]) / np.linalg.norm(sep["ASI"])
    for proto in builtin_protocols():
        assert proto.psis_ratio == pytest.approx(ratio, abs=1e-3), proto.name


def test_protocol_recognised_from_isb_and_gait2392_names(tmp_path, walk):
    """The same motion labelled the ISB way (L_IAS ...) and the OpenSim way (L.ASIS ...): each is
    recognised and maps to the model markers the table says; --mapping still overrides."""
    p, _ = walk
    isb = {"LASI": "L_IAS", "RASI": "R_IAS", "LPSI": "L_IPS", "RPSI": "R_IPS", "LKNE": "L_FLE",
           "RKNE": "R_FLE", "LANK": "L_FAL", "RANK": "R_FAL", "LHEE": "L_FCC", "RHEE": "R_FCC",
           "LTOE": "L_FM2", "RTOE": "R_FM2", "C7": "CV7", "T10": "TV10", "CLAV": "SJN", "STRN": "SXS"}
    osim = {"LASI": "L.ASIS", "RASI": "R.ASIS", "LTHI": "L.Thigh.Upper", "RTHI": "R.Thigh.Upper",
            "LKNE": "L.Knee.Lat", "RKNE": "R.Knee.Lat", "LHEE": "L.Heel", "RHEE": "R.Heel",
            "LTOE": "L.Toe.Tip", "STRN": "Sternum"}
    for name, table, proto in (("isb.c3d", isb, "isb-anatomical"), ("osim.c3d", osim, "opensim-gait2392")):
        idx = [MARKERS.index(m) for m in table]
        f = raw_c3d(tmp_path / name, list(table.values()), p[:, idx] * 1000.0)
        tr, conv = mocap.convert_all(f)[0]
        assert conv.protocol == proto and set(tr.marker_names) == set(table)
        for m in table:
            np.testing.assert_allclose(tr.p_WM[:, tr.marker_names.index(m)], p[:, MARKERS.index(m)],
                                       atol=1e-6)
        assert set(conv.missing_markers) == set(MARKERS) - set(table)
    toml = tmp_path / "mine.toml"
    toml.write_text('[markers]\nLASI = "R_IAS"\nRASI = "L_IAS"\nLTOE = "midpoint(L_FM2, R_FM2)"\n')
    tr, conv = mocap.convert_all(tmp_path / "isb.c3d", mapping=toml)[0]
    assert conv.protocol == "custom" and set(tr.marker_names) == {"LASI", "RASI", "LTOE"}
    np.testing.assert_allclose(tr.p_WM[:, tr.marker_names.index("LTOE")],
                               0.5 * (p[:, MARKERS.index("LTOE")] + p[:, MARKERS.index("RTOE")]),
                               atol=1e-6)


def _plate_c3d(path, p, kind, analog, corners, origin, units):
    ratio = 10
    assert analog.shape[1] == p.shape[0] * ratio
    A = analog.shape[0]
    return raw_c3d(path, MARKERS, p * 1000.0, analogs=analog, analog_rate=RATE * ratio,
                   analog_params={"LABELS": [f"C{i + 1}" for i in range(A)], "SCALE": [1.0] * A,
                                  "UNITS": units},
                   params=[("FORCE_PLATFORM", "CORNERS", corners[:, :, None]),
                           ("FORCE_PLATFORM", "ORIGIN", origin[:, None])],
                   int_params=[("FORCE_PLATFORM", "USED", [1]), ("FORCE_PLATFORM", "TYPE", [kind]),
                               ("FORCE_PLATFORM", "ZERO", [1, 0]),
                               ("FORCE_PLATFORM", "CHANNEL", np.arange(1, A + 1)[:, None])])


def _corners():
    """A 600 x 400 mm plate centred at (800, 100, 0) mm, plate x along lab +Y, y along lab +X
    (z down); [3, 4] in quadrant order."""
    centre = np.array([800.0, 100.0, 0.0])
    ex, ey = np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])
    return np.stack([centre + sx * 300 * ex + sy * 200 * ey
                     for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))], axis=1)


def test_type1_plate_cop_channels(tmp_path, walk):
    """Type 1: Fx Fy Fz, COP x y (mm, plate axes from the surface centre), Tz. Reaction channels
    (Vicon's sign): -(30, -50, 700) N, COP (40, -25) mm, Tz -2 N m -> by hand as the type-2 test:
    force on the body (50, -30, 700) N, COP (0.775, 0.140, 0) m, free moment +2 N m."""
    p, _ = walk
    Ta = p.shape[0] * 10
    sig = np.tile([-30.0, 50.0, -700.0, 40.0, -25.0, -2000.0], (Ta, 1)).T
    f = _plate_c3d(tmp_path / "t1.c3d", p, 1, sig, _corners(), np.array([0.0, 0.0, -40.0]),
                   ["N", "N", "N", "mm", "mm", "Nmm"])
    fp = mocap.read_trial(f).force_plates
    np.testing.assert_allclose(fp.grf[0, 7], [50.0, -30.0, 700.0], atol=1e-3)
    np.testing.assert_allclose(fp.cop[0, 7], [0.775, 0.140, 0.0], atol=1e-6)
    np.testing.assert_allclose(fp.free_moment[0, 7], 2.0, atol=1e-6)


def test_type3_kistler_plate_against_ezc3d(tmp_path, walk):
    """Type 3 (Kistler, 8 channels, ORIGIN = sensor offsets a, b and surface depth az0): the
    force is the channel sums (by hand) and COP / free moment agree with ezc3d's own type-3 code."""

    p, _ = walk
    Ta = p.shape[0] * 10
    rng = np.random.default_rng(5)
    ch = np.column_stack([rng.normal(10, 3, Ta), rng.normal(-5, 3, Ta), rng.normal(20, 3, Ta),
                          rng.normal(15, 3, Ta)] + [-rng.uniform(100, 250, Ta) for _ in range(4)])
    origin = np.array([210.0, 260.0, -41.0])
    f = _plate_c3d(tmp_path / "t3.c3d", p, 3, ch.T, _corners(), origin, ["N"] * 8)
    tr = mocap.read_trial(f)
    fp = tr.force_plates
    R = np.column_stack([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # plate axes in the lab
    F_plate = np.column_stack([ch[:, 0] + ch[:, 1], ch[:, 2] + ch[:, 3], ch[:, 4:].sum(axis=1)])
    np.testing.assert_allclose(fp.grf[0], F_plate @ R.T, atol=1e-6)
    assert (fp.grf[0, :, 2] > 0).all() and any("read as the force on the body" in n for n in tr.notes)
    ref = ezc3d.c3d(str(f), extract_forceplat_data=True)["data"]["platform"][0]
    np.testing.assert_allclose(fp.grf[0], ref["force"].T, atol=1e-6)
    np.testing.assert_allclose(fp.cop[0], ref["center_of_pressure"].T / 1000.0, atol=1e-6)
    np.testing.assert_allclose(fp.free_moment[0], ref["Tz"][2] / 1000.0, atol=1e-6)


def test_trc_time_column_rounded_like_opensim(tmp_path, walk):
    """OpenSim writes the Time column rounded to 3 decimals: at 60 Hz that is 0.017, 0.033, ...
    Accepted (with a note) when DataRate agrees within the rounding; a dropped frame is not."""
    p, _ = walk
    f = write_trc(tmp_path / "osim.trc", make_trial(p[:60], rate=60.0))
    lines = f.read_text().splitlines()
    for i in range(6, len(lines)):
        cells = lines[i].split("\t")
        cells[1] = f"{round(float(cells[1]), 3):.6f}"
        lines[i] = "\t".join(cells)
    f.write_text("\n".join(lines) + "\n")
    tr = mocap.read_trial(f)
    assert tr.rate_hz == 60.0 and tr.num_frames == 60
    assert any("Time column rounded to 0.001 s" in n for n in tr.notes)
    dropped = tmp_path / "dropped.trc"
    dropped.write_text("\n".join(lines[:30] + lines[31:]) + "\n")
    with pytest.raises(DataError, match=r"dropped\.trc: header field DataRate 60 Hz is inconsistent"):
        mocap.read_trial(dropped)


def test_plate_sign_decided_per_plate_against_gravity():
    """One plate whose channels give the force on the plate (vertical down on the body), one
    giving the reaction: both come out as the force on the body, +Z up, and only the first is
    reported as reversed; an implausible peak for the subject's mass is reported."""
    Ta = 200
    grf = np.zeros((2, Ta, 3))
    grf[:, 50:150, 2] = 600.0
    grf[0] *= -1.0  # action convention
    cop = np.where(grf[..., 2:] != 0, 0.1, np.nan) * np.ones(3)
    free = np.zeros((2, Ta, 3))
    free[0, 50:150, 2] = -1.5  # with the action sign too
    notes = []
    fp = to_model(LabPlates(grf=grf, cop=cop, free_moment=free, rate_hz=1000.0), np.eye(3), None,
                  20.0, notes)
    np.testing.assert_allclose(fp.grf[:, 100, 2], [600.0, 600.0])
    np.testing.assert_allclose(fp.free_moment[0, 100], 1.5)
    text = " | ".join(notes)
    assert "force plate 1: the channels hold the force on the plate" in text
    assert "force plate 2: the channels hold" not in text  # not reversed
    assert "force plate(s) 2: read as the force on the body" in text
    assert "peak vertical force 3.06 body weights" in text  # 600 N / (20 kg * 9.81)

"""Every real recording in the shared folder goes through `gaitdrake data inspect --json` and
gives figures a biomechanist can check: the marker protocol, events per side, cycle cadence,
walking direction, and force-plate peaks in body weights.

The folder is GAITDRAKE_REAL_DATA, else `<repo>/../shared/data/real` (its README lists the files
and their sources). Expected figures come from the files' own metadata (README, EVENT groups,
subject groups) and from physiology: a walking stance peaks at 1.0-1.5 body weights vertical,
both feet of a standing subject carry one body weight.
"""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from gaitdrake.cli import main as cli
from gaitdrake.io import mocap
from gaitdrake.io.trc import read_trc

from real_data import REAL

FILES = sorted(f.name for f in REAL.glob("*") if f.suffix.lower() in (".c3d", ".trc")) \
    if REAL.is_dir() else []

pytestmark = pytest.mark.skipif(not REAL.is_dir(), reason=f"real recordings folder {REAL} is "
                                "absent (set GAITDRAKE_REAL_DATA to a copy of shared/data/real)")

WALK_BW = (1.0, 1.5)  # peak vertical force of one walking stance, body weights

# name -> what the file must show. events: {side: (foot strikes, foot offs)}; cadence: band of
# every cycle (steps/min) and the value measured when these tests were written; forward: lab
# axis of walking; plates_bw: each plate's peak within WALK_BW, or "static": the plates sum to 1 BW.
EXPECTED = {
    "PiG_Motion-FlatFoot-Full.c3d": dict(
        protocol="plug-in-gait", mapped=20, derived=0, missing=[], approximate=[], mass=47.5,
        events={"left": (3, 2), "right": (4, 3)}, cycles=5, cadence=(110, 125), measured=117.9,
        speed=(1.05, 1.25), forward="+X", vertical="+Z", treadmill=False, plates_bw=2),
    "PiG_Calibration-FlatFoot-Full.c3d": dict(
        protocol="plug-in-gait", mapped=20, derived=0, missing=[], mass=47.5,
        events={"left": (0, 0), "right": (0, 0)}, cycles=0, vertical="+Z", treadmill=False,
        plates_bw="static"),
    "2014001_C5_01.c3d": dict(
        protocol="isb-anatomical", mapped=16, derived=0, missing=["LTHI", "RTHI", "LTIB", "RTIB"],
        approximate=[], mass=67.0, events={"left": (2, 1), "right": (2, 2)}, cycles=2, cadence=(145, 170),
        measured=156.8, speed=(2.0, 2.4), forward="+X", vertical="+Z", treadmill=False, plates_bw=2),
    "subject01_walk1.trc": dict(
        protocol="opensim-gait2392", mapped=11, derived=2,
        missing=["LKNE", "RKNE", "LANK", "RANK", "C7", "T10", "CLAV"], mass=72.6,
        approximate=["LTHI", "LTIB", "LTOE", "RTHI", "RTIB", "RTOE", "STRN"],
        events={"left": (0, 0), "right": (0, 0)}, cycles=1, cadence=(90, 110), measured=97.6,
        speed=(1.0, 1.3), forward="+X", vertical="+Y", treadmill=True, plates_bw=2),
    "subject01_static.trc": dict(
        protocol="opensim-gait2392", mapped=15, derived=2, missing=["C7", "T10", "CLAV"],
        mass=72.6, events={"left": (0, 0), "right": (0, 0)}, cycles=0, vertical="+Y",
        treadmill=False, plates_bw=None),
}


def inspect_json(capsys, *argv) -> dict:
    rc = cli.main(["data", "inspect", *argv, "--json"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    return json.loads(out.out)


@pytest.mark.parametrize("name", FILES)
def test_real_file_inspects(capsys, name):
    d = inspect_json(capsys, str(REAL / name))
    assert d["frames"] > 0 and d["protocol"]["name"] and d["markers"]
    want = EXPECTED.get(name)
    if want is None:  # a file added to the folder later: it must at least read
        return
    proto = d["protocol"]
    assert proto["name"] == want["protocol"]
    assert len(proto["mapped"]) == want["mapped"] and len(proto["derived"]) == want["derived"]
    assert proto["missing"] == want["missing"] == d["missing_markers"]
    if "approximate" in want:  # mapped to a landmark near, not at, the Plug-in-Gait place
        assert sorted(proto["approximate"]) == want["approximate"]
    assert d["mass_kg"] == pytest.approx(want["mass"])
    assert d["axes"]["vertical"] == want["vertical"]
    assert d["treadmill"]["detected"] is want["treadmill"]
    got = {side: (n["foot_strike"], n["foot_off"]) for side, n in d["events"].items()}
    assert got == want["events"]
    _check_cycles(d, want)
    _check_plates(d, want)


def _check_cycles(d: dict, want: dict) -> None:
    assert len(d["cycles"]) == want["cycles"]
    if not want["cycles"]:
        return
    assert d["axes"]["forward"] == want["forward"]
    lo, hi = want["cadence"]
    cad = [c["cadence_steps_per_min"] for c in d["cycles"]]
    assert all(lo <= x <= hi for x in cad), cad
    assert np.mean(cad) == pytest.approx(want["measured"], abs=1.0)
    slo, shi = want["speed"]
    assert all(slo <= c["speed_m_s"] <= shi for c in d["cycles"])


def _check_plates(d: dict, want: dict) -> None:
    plates = want["plates_bw"]
    if plates is None:
        assert d["force_plates"] == 0
        return
    if plates == "static":
        assert d["force_plates"] == 2
        return
    assert d["force_plates"] == plates
    for p in d["plates"]:
        assert WALK_BW[0] <= p["peak_vertical_bw"] <= WALK_BW[1], p


@pytest.mark.skipif("PiG_Calibration-FlatFoot-Full.c3d" not in FILES, reason="file absent")
def test_static_trial_plates_carry_one_body_weight():
    """Standing on two plates: the vertical forces on the body add up to the body weight."""
    tr = mocap.read_trial(REAL / "PiG_Calibration-FlatFoot-Full.c3d")
    fp = tr.force_plates
    total = fp.grf[:, :, 2].sum(axis=0)
    assert np.median(total) / (tr.mass_kg * 9.81) == pytest.approx(1.0, abs=0.05)


@pytest.mark.skipif("PiG_Motion-FlatFoot-Full.c3d" not in FILES, reason="file absent")
def test_vicon_plates_cop_under_the_stance_foot():
    """The plate's COP lies under the foot that stands on it: within 0.15 m horizontally of the
    mean of that foot's heel and toe markers, mid-stance; the force on the body points up."""
    tr = mocap.read_trial(REAL / "PiG_Motion-FlatFoot-Full.c3d")
    fp = tr.force_plates
    ratio = int(round(fp.rate_hz / tr.rate_hz))
    for p in range(fp.grf.shape[0]):
        k = int(np.flatnonzero(fp.loaded[p]).mean())  # mid-stance sample
        frame = k // ratio
        foot = {s: np.mean([tr.p_WM[frame, tr.marker_names.index(s + m)] for m in ("HEE", "TOE")],
                           axis=0) for s in "LR"}
        d = min(np.linalg.norm(foot[s][:2] - fp.cop[p, k, :2]) for s in "LR")
        assert d < 0.15 and fp.grf[p, k, 2] > 0


@pytest.mark.skipif("subject01_walk1.trc" not in FILES, reason="file absent")
def test_opensim_grf_beside_the_trc_and_by_option(capsys, tmp_path):
    """subject01_walk1_grf.mot is found beside the TRC; a copy of the TRC alone has no plates,
    and `--grf FILE.mot` attaches them again."""
    d = inspect_json(capsys, str(REAL / "subject01_walk1.trc"))
    assert d["force_plates"] == 2 and any("found beside the TRC" in n for n in d["notes"])
    alone = shutil.copy(REAL / "subject01_walk1.trc", tmp_path / "walk.trc")
    assert inspect_json(capsys, str(alone))["force_plates"] == 0
    given = inspect_json(capsys, str(alone), "--grf", str(REAL / "subject01_walk1_grf.mot"))
    assert [p["peak_vertical_n"] for p in given["plates"]] == [p["peak_vertical_n"] for p in d["plates"]]
    assert given["mass_kg"] is None and given["plates"][0]["peak_vertical_bw"] is None


@pytest.mark.skipif("subject01_walk1.trc" not in FILES, reason="file absent")
def test_opensim_plates_in_the_model_frame():
    """The .mot is Y-up like the TRC: in the model frame the force on the body is +Z while loaded,
    and the right foot's plate (the first, ground_force) has its COP right of the left one's."""
    tr = mocap.read_trial(REAL / "subject01_walk1.trc")
    fp = tr.force_plates
    assert fp.rate_hz == 600.0 and fp.grf.shape[1] == tr.num_frames * 10
    for p in range(2):
        assert (fp.grf[p, fp.loaded[p], 2] > 0).all()
    assert np.nanmean(fp.cop[0, :, 1]) < np.nanmean(fp.cop[1, :, 1])
    rhee = tr.p_WM[:, tr.marker_names.index("RHEE"), 1]
    assert np.nanmean(rhee) < 0  # model Y is left: the right heel is on the -Y side


@pytest.mark.skipif("subject01_walk1.trc" not in FILES, reason="file absent")
def test_opensim_trc_rounded_time_column_accepted():
    rec = mocap.with_opensim_files(read_trc(REAL / "subject01_walk1.trc"),
                                   REAL / "subject01_walk1.trc", None)
    assert rec.rate_hz == 60.0 and rec.p_LM.shape[0] == 151
    assert any("Time column rounded to 0.001 s" in n for n in rec.notes)

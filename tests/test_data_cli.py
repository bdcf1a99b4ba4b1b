"""`gaitdrake data inspect` and `gaitdrake data synth`: output, and bad input -> one clear line, exit 2."""
from __future__ import annotations

import json
import struct
import sys
import types

import numpy as np
import pytest

from gaitdrake.cli import main as cli

from gaitdrake.io import mocap
from gaitdrake.io.c3d import write_c3d
from gaitdrake.io.trc import write_trc
from gaitdrake.io.records import ForcePlates
from gaitdrake.body.skeleton import MARKERS
from test_mocap import compass_walk, make_trial, raw_c3d


@pytest.fixture(scope="module")
def walk(skeleton):
    return compass_walk(skeleton, frames=240)


@pytest.fixture()
def good_c3d(tmp_path, walk):
    p, events = walk
    mask = np.ones(p.shape[:2], bool)
    mask[30:42, MARKERS.index("LTHI")] = False
    Ta = p.shape[0] * 10
    grf = np.tile([0.0, 0.0, 700.0], (Ta, 1))
    cop = np.tile([0.6, 0.1, 0.0], (Ta, 1))
    plates = ForcePlates(grf=grf[None], cop=cop[None], free_moment=np.zeros((1, Ta)), rate_hz=1000.0)
    tr = make_trial(p, events, mask, height_m=1.8, mass_kg=80.0, subject="Sam", force_plates=plates)
    return write_c3d(tmp_path / "good.c3d", tr, subject_prefix="Sam")


def run(capsys, *argv):
    rc = cli.main(list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_inspect_json(capsys, good_c3d):
    rc, out, err = run(capsys, "data", "inspect", str(good_c3d), "--json")
    assert rc == 0, err
    d = json.loads(out)
    for key in ("frames", "rate_hz", "units_in_file", "markers", "missing_markers", "gaps", "events",
                "cycles", "treadmill", "force_plates", "axes", "notes"):
        assert key in d
    assert d["frames"] == 240 and d["rate_hz"] == 100.0 and d["units_in_file"] == "mm"
    assert d["markers"] == list(MARKERS) and d["missing_markers"] == []
    assert d["gaps"]["LTHI"] == pytest.approx(12 / 240) and d["gaps"]["LASI"] == 0.0
    # compass_walk: a strike every 0.55 s from 0.55 s on, alternating r, l, r, l
    assert d["events"] == {"left": {"foot_strike": 2, "foot_off": 2},
                           "right": {"foot_strike": 2, "foot_off": 2}}
    assert d["treadmill"]["detected"] is False and d["force_plates"] == 1
    assert d["axes"]["vertical"] == "+Z" and d["axes"]["forward"] == "+X"
    assert d["subject"] == "Sam" and d["height_m"] == pytest.approx(1.8)
    assert len(d["cycles"]) >= 2
    for c in d["cycles"]:  # stride = two steps of 0.55 s -> 109.1 steps/min
        assert c["cadence_steps_per_min"] == pytest.approx(60 / 0.55, rel=0.02)
        assert {"stride_length_m", "speed_m_s"} <= set(c)


def test_inspect_text(capsys, good_c3d):
    rc, out, err = run(capsys, "data", "inspect", str(good_c3d))
    assert rc == 0, err
    assert "240 frames at 100 Hz" in out and "LTHI 5.0%" in out and "force plates: 1" in out
    assert "vertical lab +Z, forward lab +X; overground" in out
    assert "protocol: Vicon Plug-in-Gait (lower or full body) (20 mapped, 0 derived, 0 missing)" in out
    # 700 N on an 80 kg subject: 700 / (80 * 9.81) = 0.89 body weights
    assert "plate 1: peak vertical force 700 N = 0.89 body weights" in out


def test_inspect_options_reach_the_reader(capsys, good_c3d):
    rc, out, _ = run(capsys, "data", "inspect", str(good_c3d), "--json", "--belt-speed", "0.5")
    d = json.loads(out)
    assert rc == 0 and d["treadmill"] == {"detected": True, "belt_speed_m_s": 0.5,
                                          "belt_speed_source": "given"}


def _analog_rate_patched(path, old: float, new: float):
    """Overwrite the ANALOG:RATE value in the parameter section (ezc3d's writer would recompute
    it). The float follows the parameter's name 'RATE' within a few bytes."""
    data = bytearray(path.read_bytes())
    needle = struct.pack("<f", old)
    at = [i for i in range(len(data) - 4) if data[i:i + 4] == needle
          and b"RATE" in data[max(0, i - 12):i]]
    assert len(at) == 1
    data[at[0]:at[0] + 4] = struct.pack("<f", new)
    path.write_bytes(bytes(data))
    return path


def _bad_inputs(tmp_path, walk):
    p, _ = walk
    good = write_c3d(tmp_path / "g.c3d", make_trial(p))
    data = good.read_bytes()
    trunc = tmp_path / "truncated.c3d"
    trunc.write_bytes(data[: len(data) // 2 + 100])
    corrupt = tmp_path / "corrupt.c3d"
    corrupt.write_bytes(b"\x00\x11garbage" * 300)
    wrong = tmp_path / "trial.txt"
    wrong.write_text("1 2 3\n")
    zero = tmp_path / "zero.trc"
    lines = write_trc(tmp_path / "z.trc", make_trial(p[:3])).read_text().splitlines()[:6]
    zero.write_text("\n".join(lines) + "\n")
    nomap = raw_c3d(tmp_path / "nomap.c3d", [f"M{i}" for i in range(5)], p[:, :5] * 1000.0)
    Ta = p.shape[0] * 10
    ana = raw_c3d(tmp_path / "rates.c3d", MARKERS, p * 1000.0, analogs=np.ones((6, Ta)),
                  analog_rate=1000.0, analog_params={"LABELS": [f"F{i}" for i in range(6)],
                                                     "SCALE": [1.0] * 6},
                  params=[("FORCE_PLATFORM", "USED", 1), ("FORCE_PLATFORM", "TYPE", [2.0]),
                          ("FORCE_PLATFORM", "CORNERS", np.zeros((3, 4, 1))),
                          ("FORCE_PLATFORM", "ORIGIN", np.zeros((3, 1))),
                          ("FORCE_PLATFORM", "CHANNEL", np.arange(1.0, 7.0)[:, None])])
    _analog_rate_patched(ana, 1000.0, 1234.0)
    trc = write_trc(tmp_path / "rate.trc", make_trial(p[:30]))
    t = trc.read_text().splitlines()
    t[2] = t[2].replace("100\t100", "60\t60", 1)
    trc.write_text("\n".join(t) + "\n")
    return [
        (trunc, r"truncated\.c3d: (truncated C3D|not a readable C3D file)"),  # c3d_check or the size check
        (corrupt, r"corrupt\.c3d: not a readable C3D file"),
        (wrong, r"trial\.txt: unsupported file type '\.txt'"),
        (zero, r"zero\.trc: zero frames"),
        (nomap, r"nomap\.c3d: no marker maps to the model's markers.*M0 M1"),
        (ana, r"rates\.c3d: ANALOG:RATE 1234 Hz is not an integer multiple of POINT:RATE 100 Hz"),
        (trc, r"rate\.trc: header field DataRate 60 Hz is inconsistent with the Time column"),
        (tmp_path / "absent.c3d", r"absent\.c3d: no such file"),
    ]


def test_bad_inputs_one_line_exit_2(capsys, tmp_path, walk):
    import re

    for path, pattern in _bad_inputs(tmp_path, walk):
        rc, out, err = run(capsys, "data", "inspect", str(path))
        assert rc == 2, (path, out, err)
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
        assert re.search(pattern, err), (pattern, err)


def test_all_gap_marker_reported_not_fatal(capsys, tmp_path, walk):
    p, _ = walk
    mask = np.ones(p.shape[:2], bool)
    mask[:, MARKERS.index("STRN")] = False
    f = write_c3d(tmp_path / "strn.c3d", make_trial(p, mask=mask))
    rc, out, _ = run(capsys, "data", "inspect", str(f), "--json")
    d = json.loads(out)
    assert rc == 0 and d["all_gap_markers"] == ["STRN"] and d["gaps"]["STRN"] == 1.0
    assert any("no valid frame" in n and "STRN" in n for n in d["notes"])


def test_synth_calls_generate_corpus(capsys, tmp_path, monkeypatch):
    calls = []

    def generate_corpus(out_dir, subjects, trials, seed):
        calls.append((str(out_dir), subjects, trials, seed))
        return [tmp_path / f"t{i}.c3d" for i in range(subjects * trials)]

    monkeypatch.setitem(sys.modules, "gaitdrake.data.synth",
                        types.SimpleNamespace(generate_corpus=generate_corpus))
    rc, out, _ = run(capsys, "data", "synth", "--out", str(tmp_path), "--subjects", "3",
                     "--trials", "2", "--seed", "9")
    assert rc == 0 and calls == [(str(tmp_path), 3, 2, 9)]
    assert "wrote 6 trial file(s)" in out
    rc, _, err = run(capsys, "data", "synth", "--out", str(tmp_path), "--subjects", "0")
    assert rc == 2 and "--subjects" in err and len(calls) == 1


def test_inspect_lencioni_file_lists_its_walking_trials(capsys, tmp_path, walk):
    from test_mocap import lencioni_mat

    p, _ = walk
    f = lencioni_mat(tmp_path / "Subject4.mat", p * 1000.0)
    rc, out, err = run(capsys, "data", "inspect", str(f), "--json")
    assert rc == 0, err
    d = json.loads(out)
    assert [t["path"].rsplit("#", 1)[1] for t in d["trials"]] == ["Data(1)", "Data(3)"]
    assert d["trials"][0]["format"] == "lencioni-mat" and d["trials"][0]["missing_markers"] == [
        "LTIB", "RTIB", "T10"]
    rc, out, _ = run(capsys, "data", "inspect", str(f))
    assert rc == 0 and out.count("Subject4.mat#Data(") == 2


def test_inspect_directory_reports_bad_files_and_fails(capsys, tmp_path, walk):
    p, _ = walk
    write_c3d(tmp_path / "a.c3d", make_trial(p))
    (tmp_path / "b.c3d").write_bytes(b"junk" * 100)
    write_trc(tmp_path / "c.trc", make_trial(p))
    rc, out, err = run(capsys, "data", "inspect", str(tmp_path), "--json")
    d = json.loads(out)
    assert rc == 0 and [t["path"].rsplit("/", 1)[1] for t in d["trials"]] == ["a.c3d", "c.trc"]
    assert len(d["errors"]) == 1 and "b.c3d: not a readable C3D file" in d["errors"][0]["error"]
    assert err.count("gaitdrake: skipped ") == 2 and "b.c3d" in err and "Traceback" not in err

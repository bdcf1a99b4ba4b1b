"""Damaged and hostile input (issue 27): the C3D pre-check, marker sanity, and a seeded fuzz.

The fuzz mutates the shared real recordings (skipped where they are absent), gaitdrake's own
C3D/TRC output for a synthetic trial and the demo config with benchmarks/fuzz.py's mutators,
bounded in count. Every outcome must be a result (exit 0) or one line with exit 2: never a
signal, a traceback or a hang. Part runs through the `gaitdrake` command in subprocesses, the
bulk through benchmarks/fuzz.py in its own process, which forks a child per input that calls
what the command calls (the same detection of signals and tracebacks, without a Python start-up
per input). Config loading is pure Python and runs in this process.
"""
from __future__ import annotations

import importlib.util
import json
import random
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gaitdrake.errors import DataError, GaitdrakeError
from gaitdrake.io import mocap
from gaitdrake.io.c3d import write_c3d
from gaitdrake.io.c3d_check import check_c3d
from gaitdrake.io.lab import LabRecording
from gaitdrake.io.markers import MARKERS
from gaitdrake.io.sanity import MAX_SPEED_M_S, mask_impossible

_spec = importlib.util.spec_from_file_location(
    "gaitdrake_fuzz_bench", Path(__file__).resolve().parent.parent / "benchmarks" / "fuzz.py")
fuzz = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fuzz)

GAITDRAKE = [sys.executable, "-m", "gaitdrake.cli.main"]
CLEAN = ("ok", "clean_error", "bare_error")  # exit 0, or one stderr line with exit 2


@pytest.fixture(scope="module")
def seeds(tmp_path_factory):
    return fuzz.seed_files(tmp_path_factory.mktemp("seeds"))


def run_cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([*GAITDRAKE, *map(str, args)], capture_output=True, text=True,
                          timeout=600)


def assert_one_line_or_ok(proc: subprocess.CompletedProcess, what: str) -> None:
    assert proc.returncode in (0, 2), (what, proc.returncode, proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr, (what, proc.stderr[-2000:])
    if proc.returncode == 2:
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("gaitdrake: error: "), (what, proc.stderr)


# ----------------------------------------------------------------------------- the crash case


def test_issue_crash_case_is_one_line_exit_2(tmp_path):
    src = fuzz.REAL_DATA / fuzz.CRASH_CASE[0]
    if not src.is_file():
        pytest.skip(f"{src} not available")
    b = bytearray(src.read_bytes())
    assert b[fuzz.CRASH_CASE[1]] == 0x00
    b[fuzz.CRASH_CASE[1]] = fuzz.CRASH_CASE[2]
    f = tmp_path / "flat.c3d"
    f.write_bytes(bytes(b))
    proc = run_cli("data", "inspect", f, "--json")
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        f"gaitdrake: error: {f}: not a readable C3D file: parameter 'USED' (byte 10521): "
        "-4 dimensions (a C3D parameter has 0 to 7)"]


# ----------------------------------------------------------------------------- the pre-check


def test_check_agrees_with_ezc3d_on_intact_files(seeds, tmp_path):
    import ezc3d

    for name, data in {**seeds["c3d"]}.items():
        f = tmp_path / name
        f.write_bytes(data)
        params = check_c3d(f)
        ref = ezc3d.c3d(str(f))["parameters"]
        for (group, pname), p in params.items():
            if p.type == -1 or group not in ref or pname not in ref[group]:
                continue
            want = np.ravel(np.asarray(ref[group][pname]["value"], dtype=float), order="F")
            assert np.allclose(np.asarray(p.values, dtype=float), want, rtol=1e-6, atol=0), \
                (name, group, pname)
        used = int(np.ravel(ref["POINT"]["USED"]["value"])[0])
        assert params[("POINT", "USED")].first() == used > 0


def _record_type_offset(data: bytes, group: str, name: str, params) -> int:
    p = params[(group, name)]
    return p.at + 2 + abs(struct.unpack_from("b", data, p.at)[0]) + 2


@pytest.mark.parametrize("damage, match", [
    ("negative_dims", r"parameter 'USED' \(byte \d+\): -4 dimensions"),
    ("char_scalar", r"parameter 'RATE' \(byte \d+\): a char parameter without dimensions"),
    ("bad_type", r"parameter 'RATE' \(byte \d+\): data type 3 is not"),
    ("empty_used", r"parameter POINT:USED is empty"),
    ("labels_numeric", r"parameter POINT:LABELS is byte; it must be text"),
    ("processor", r"parameter section: processor type 90 is not 84"),
    ("key", r"header byte 2 is 0x00, not the C3D key 0x50"),
    ("pointer", r"parameter 'USED' \(byte \d+\): the pointer to the next record \(\d+\) is "
                r"not where the record ends"),
    ("cut_params", r"parameter section announces \d+ blocks but the file ends"),
    ("huge_analog_rate", r"ANALOG:RATE is 1e\+30 Hz"),
    ("no_analog_scale", r"parameter ANALOG:SCALE lists 0 values for ANALOG:USED = 12 channels"),
])
def test_check_names_file_and_field(seeds, tmp_path, damage, match):
    data = bytearray(seeds["c3d"]["writer_mm.c3d"])
    f = tmp_path / "w.c3d"
    f.write_bytes(bytes(data))
    params = check_c3d(f)
    used = _record_type_offset(data, "POINT", "USED", params)
    rate = _record_type_offset(data, "POINT", "RATE", params)
    sec = (data[0] - 1) * 512
    if damage == "negative_dims":
        data[used + 1] = 0xFC
    elif damage == "char_scalar":
        data[rate], data[rate + 1] = 0xFF, 0
    elif damage == "bad_type":
        data[rate] = 3
    elif damage == "empty_used":  # scalar -> dims [0]; the record keeps its length (the value's
        # second byte becomes the description length, the old description grows by one byte)
        data[used + 1], data[used + 2], data[used + 3] = 1, 0, data[used + 4] + 1
    elif damage == "labels_numeric":
        data[_record_type_offset(data, "POINT", "LABELS", params)] = 1  # byte: the same length
    elif damage == "processor":
        data[sec + 3] = 90
    elif damage == "key":
        data[1] = 0
    elif damage == "pointer":
        pointer = struct.unpack_from("<H", data, used - 2)[0]
        data[used - 2:used] = (pointer + 2).to_bytes(2, "little")
    elif damage == "cut_params":
        del data[sec + 600:]
    elif damage == "huge_analog_rate":
        at = _record_type_offset(data, "ANALOG", "RATE", params)
        data[at + 2:at + 6] = struct.pack("<f", 1e30)
    elif damage == "no_analog_scale":  # renamed: ezc3d would index an empty scale vector
        at = params[("ANALOG", "SCALE")].at
        data[at + 2:at + 7] = b"SCALX"
    f.write_bytes(bytes(data))
    with pytest.raises(DataError, match=r"w\.c3d: not a readable C3D file: " + match) as e:
        check_c3d(f)
    assert "\n" not in str(e.value)


# ----------------------------------------------------------------------------- marker sanity


def _walk(frames=200, rate=100.0):
    """[T, 3, 3] three markers (m): forward at 1.3 m/s, the third swinging up to ~5 m/s."""
    t = np.arange(frames) / rate
    p = np.zeros((frames, 3, 3))
    p[:, :, 0] = 1.3 * t[:, None] + [0.0, 0.1, 0.2]
    p[:, :, 2] = [1.0, 0.9, 0.1]
    p[:, 2, 0] += 0.4 * np.sin(2 * np.pi * t)  # up to 1.3 + 2.5 m/s
    return p


def test_sanity_leaves_plausible_data_alone():
    p = _walk()
    p[50:70, 1] = np.nan  # a gap: the marker may have moved meanwhile
    p[70:, 1, 0] += 0.2
    before = p.copy()
    assert mask_impossible(p, 100.0, ["A", "B", "C"]) == []
    np.testing.assert_array_equal(np.isnan(p), np.isnan(before))
    np.testing.assert_array_equal(p[~np.isnan(p)], before[~np.isnan(before)])


def test_sanity_masks_spike_far_point_and_offset_run():
    p = _walk()
    p[100, 0, 2] += 1.0  # one-frame spike of 1 m: 100 m/s in and out
    p[30, 1] = [4e3, 0.0, 0.0]  # 4 km away: a corrupted float
    p[150:160, 2, 1] += 2.0  # 10 frames displaced by 2 m
    p[10, 2, 0] = np.inf
    notes = mask_impossible(p, 100.0, ["A", "B", "C"])
    bad = np.isnan(p).any(axis=2)
    want = np.zeros_like(bad)
    want[100, 0] = want[30, 1] = want[10, 2] = True
    want[150:160, 2] = True
    np.testing.assert_array_equal(bad, want)
    text = " | ".join(notes)
    assert "non-finite marker coordinates masked as gaps: C 1" in text
    assert "more than 50 m from the trial's median position masked as gaps: B 1" in text
    assert f"faster than {MAX_SPEED_M_S:g} m/s masked as gaps: A 1, C 10" in text


def test_sanity_keeps_the_longest_run_after_a_step():
    p = _walk()
    p[120:, 0, 1] += 5.0  # the marker steps 5 m at frame 120 and stays there (80 frames)
    mask_impossible(p, 100.0, ["A", "B", "C"])
    assert np.isnan(p[120:, 0]).all() and np.isfinite(p[:120, 0]).all()


def test_sanity_points_at_the_units_when_nearly_everything_is_impossible():
    p = _walk() * 1000.0  # millimetres read as metres: 1.3 km/s
    notes = mask_impossible(p, 100.0, ["A", "B", "C"])
    assert np.isnan(p).any(axis=2).mean() > 0.9
    assert notes[-1] == ("most marker samples are physically impossible: check the file's "
                         "length units")


def test_to_trial_masks_impossible_samples_before_the_trial(seeds):
    p = fuzz.synthetic_trial(plates=False).p_WM.copy()  # model frame = lab frame here
    j = MARKERS.index("LHEE")
    p[60, j, 2] += 3.0
    rec = LabRecording(labels=MARKERS, channel_kind=(None,) * len(MARKERS), p_LM=p, rate_hz=100.0,
                       units_in_file="m", source="spike.c3d")
    trial, _ = mocap.to_trial(rec, vertical="+Z", forward="+X", treadmill=False)
    assert not trial.mask[60, j] and np.isnan(trial.p_WM[60, j]).all()
    assert trial.mask[59, j] and trial.mask[61, j]
    assert any("jump faster than 30 m/s masked as gaps: LHEE 1" in n for n in trial.notes)


# ----------------------------------------------------------------------------- the fuzz


def test_fuzz_files_through_the_cli(seeds, tmp_path):
    for i, (label, suffix, data) in enumerate(fuzz.file_mutants(seeds, 8, seed=1)):
        f = tmp_path / f"m{i}{suffix}"
        f.write_bytes(data)
        assert_one_line_or_ok(run_cli("data", "inspect", f, "--json"), label)


def test_fuzz_files_and_configs_in_children(tmp_path):
    """benchmarks/fuzz.py at a small scale, in its own process (it forks a child per input)."""
    out = tmp_path / "fuzz.json"
    proc = subprocess.run([sys.executable, str(Path(fuzz.__file__)), "--files", "160", "--configs",
                           "60", "--seed", "2", "--repeats", "0", "--timeout", "300",
                           "--json", str(out)], capture_output=True, text=True, timeout=3600)
    assert out.is_file(), proc.stderr[-3000:]
    res = json.loads(out.read_text())
    for what, n in (("files", 160), ("configs", 60)):
        counts = res["counts"][what]
        assert sum(counts.values()) == n
        assert set(counts) <= set(CLEAN), (what, counts, res["examples"])
        assert counts.get("ok", 0) >= 2 and counts.get("clean_error", 0) >= 5, (what, counts)
    assert proc.returncode == 0, proc.stdout[-3000:]


def test_fuzz_configs_through_the_cli(tmp_path):
    """Mutated configs loaded here (what `train --config` does first: pure Python, so in this
    process); a few that do not load go through `gaitdrake train --config` (each imports torch)."""
    failing = []
    for i, (label, data) in enumerate(fuzz.config_mutants(60, seed=4)):
        f = tmp_path / f"c{i}.toml"
        f.write_bytes(data)
        try:
            fuzz.load_config(str(f))
        except GaitdrakeError as e:
            assert "\n" not in str(e).strip() and str(f) in str(e), (label, str(e))
            failing.append((label, f))
        except fuzz.CLI_ERRORS:
            failing.append((label, f))
    assert failing and failing[0][0] == "demo.toml:lr_fast"
    rng = random.Random(0)
    for label, f in [failing[0]] + rng.sample(failing[1:], min(2, len(failing) - 1)):
        proc = run_cli("train", "--config", f, "--out", tmp_path / "run")
        assert proc.returncode == 2, (label, proc.stderr[-2000:])
        assert_one_line_or_ok(proc, label)
        assert str(f) in proc.stderr, (label, proc.stderr)
    assert not (tmp_path / "run").exists()


def test_writer_output_survives_a_round_trip_unmasked(tmp_path):
    """The fuzz's seed trial is plausible: nothing of it is masked by the sanity check."""
    tr = fuzz.synthetic_trial()
    back = mocap.read_trial(write_c3d(tmp_path / "s.c3d", tr), vertical="+Z", forward="+X",
                            treadmill=False)
    assert not any("masked as gaps" in n and "marker samples" in n for n in back.notes)
    np.testing.assert_array_equal(back.mask, tr.mask)

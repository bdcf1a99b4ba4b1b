"""Batches (issue 27): a folder or a list of files with one damaged file among good ones.

`data inspect`, `audit`, `view`, training's data loading and `evaluate` report each unusable file in one line on stderr
("gaitdrake: skipped FILE: reason"), go on with the good ones, end with a summary line and exit
0; with --strict they exit 2; when no file is usable, one line and exit 2. The damaged files are
a copy of a real recording with the byte that used to crash the C3D library changed (the shared
data; a damaged copy of our own C3D output where it is absent) and a truncated C3D; the good
files are synthetic walking trials written as C3D and TRC.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gaitdrake.cli import main as cli
from gaitdrake.errors import DataError
from gaitdrake.io import mocap
from gaitdrake.io.c3d import write_c3d
from gaitdrake.io.records import read_metrics
from gaitdrake.io.trc import write_trc
from gaitdrake.vae import config as C
from gaitdrake.vae import run as R
from gaitdrake.vae import train as T
from gaitdrake.viz.recording import read_recording

from test_model import TINY, make_trials
from real_data import REAL as REAL_DATA

REAL = REAL_DATA / "PiG_Motion-FlatFoot-Full.c3d"
GOOD = ("s0.c3d", "s1.trc")
BAD = ("bad.c3d", "trunc.c3d")


def _damage(src: Path) -> bytes:
    """The real recording with byte 10530 set to 0xFC (a parameter's dimension count made
    negative: the byte that crashed the C3D library); without the shared data, junk."""
    if not src.exists():
        return b"junk" * 100
    b = bytearray(src.read_bytes())
    b[10530] = 0xFC
    return bytes(b)


def _folder(root: Path, trials) -> Path:
    """GOOD written from the first two trials (subjects s0, s1), then BAD."""
    root.mkdir(parents=True, exist_ok=True)
    write_c3d(root / GOOD[0], trials[0])
    write_trc(root / GOOD[1], trials[1])
    (root / BAD[0]).write_bytes(_damage(REAL))
    whole = (root / GOOD[0]).read_bytes()
    (root / BAD[1]).write_bytes(whole[: len(whole) * 2 // 3])
    return root


@pytest.fixture(scope="module")
def trials(skeleton):
    return make_trials(skeleton, n_subjects=4, seconds=0.6)


@pytest.fixture(scope="module")
def folder(tmp_path_factory, trials) -> Path:
    return _folder(tmp_path_factory.mktemp("batch"), trials)


def run(capsys, *argv):
    rc = cli.main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def assert_reports_skipped(err: str, folder: Path, total: int) -> None:
    """One "skipped" line naming each damaged file, then the summary line; no traceback."""
    lines = err.strip().splitlines()
    for name in BAD:
        assert sum(line.startswith(f"gaitdrake: skipped {folder / name}: ") for line in lines) == 1
    assert any(line.startswith(f"gaitdrake: skipped {len(BAD)} of {total} inputs (")
               and "truncated C3D" in line for line in lines), err
    assert "Traceback" not in err and not any(n in err for n in GOOD)


def assert_strict_fails(rc: int, err: str, folder: Path) -> None:
    assert rc == 2 and "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith("gaitdrake: error: --strict: 2 of 4 inputs")
    assert all(str(folder / n) in err for n in BAD)


# ----------------------------------------------------------------------------- library


def test_convert_batch_keeps_the_good_and_names_the_damaged(folder, trials):
    batch = mocap.convert_batch([folder])
    assert [Path(t.source).name for t in batch.trials] == sorted(GOOD)
    assert batch.trials[0].subject == trials[0].subject  # (a TRC file names no subject)
    for t, ref in zip(batch.trials, trials[:2]):  # the model frame is the trials' own frame
        ref_p = ref.p_WM[:, [ref.marker_names.index(m) for m in t.marker_names]]
        assert t.num_frames == ref.num_frames and np.abs(t.p_WM - ref_p).max() < 1e-3
    assert [Path(p).name for p, _ in batch.skipped] == list(BAD) and batch.total == 4
    reasons = dict((Path(p).name, r) for p, r in batch.skipped)
    assert reasons["trunc.c3d"].startswith("truncated C3D") and str(folder) not in reasons["bad.c3d"]
    with pytest.raises(DataError, match="bad.c3d"):
        mocap.read_trials(folder)  # one file or a directory without the batch: the first error


def test_read_batch_reports_and_checks(folder, capsys):
    batch = mocap.read_batch([folder / GOOD[1], folder / BAD[0]])
    assert [Path(t.source).name for t in batch.trials] == [GOOD[1]]
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0].startswith(f"gaitdrake: skipped {folder / BAD[0]}: not a readable C3D file")
    assert err[1].startswith("gaitdrake: skipped 1 of 2 inputs (1 not a readable C3D file)")
    with pytest.raises(DataError, match="--strict: 1 of 2 inputs unusable"):
        mocap.read_batch([folder / GOOD[1], folder / BAD[0]], strict=True)
    with pytest.raises(DataError, match=r"none of the 2 inputs is usable \(1 not a readable C3D"):
        mocap.read_batch([folder / b for b in BAD])
    with pytest.raises(DataError, match="nothing.c3d: no such file"):
        mocap.read_batch([folder / "nothing.c3d"])


# ----------------------------------------------------------------------------- data inspect


def test_inspect_folder(capsys, folder):
    rc, out, err = run(capsys, "data", "inspect", folder, "--json")
    d = json.loads(out)
    assert rc == 0 and set(d) >= {"path", "trials", "errors"} and d["path"] == str(folder)
    assert [Path(t["path"]).name for t in d["trials"]] == sorted(GOOD)
    assert [Path(e["path"]).name for e in d["errors"]] == list(BAD)
    assert d["errors"][1]["error"].startswith(f"{folder / BAD[1]}: truncated C3D")
    assert_reports_skipped(err, folder, 4)
    rc, out, err = run(capsys, "data", "inspect", folder)  # the text summary of the good ones
    assert rc == 0 and all(f"{folder / n}: 60 frames" in out for n in GOOD)
    assert_reports_skipped(err, folder, 4)


def test_inspect_list_strict_and_all_bad(capsys, folder):
    rc, out, err = run(capsys, "data", "inspect", *(folder / n for n in (*GOOD, *BAD)), "--json")
    assert rc == 0 and len(json.loads(out)["trials"]) == 2 and json.loads(out)["path"][0] == str(folder / GOOD[0])
    assert_reports_skipped(err, folder, 4)
    rc, _, err = run(capsys, "data", "inspect", folder, "--strict")
    assert_strict_fails(rc, err, folder)
    rc, out, err = run(capsys, "data", "inspect", *(folder / n for n in BAD), "--json")
    assert rc == 2 and out == "" and len(err.strip().splitlines()) == 1
    assert err.startswith("gaitdrake: error: none of the 2 inputs is usable")


# ----------------------------------------------------------------------------- audit and view


def test_audit_folder(capsys, folder):
    rc, out, err = run(capsys, "audit", folder, "--json")
    res = json.loads(out)
    assert rc == 0 and sorted(r["name"] for r in res) == sorted(GOOD)
    assert_reports_skipped(err, folder, 4)
    rc, out, err = run(capsys, "audit", *(folder / n for n in GOOD), "--json")
    assert rc == 0 and err == "" and json.loads(out) == res  # as if only the good ones were given
    rc, _, err = run(capsys, "audit", folder / BAD[1], folder / BAD[0])
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "none of the 2 inputs" in err


def test_audit_strict(capsys, folder):
    rc, out, err = run(capsys, "audit", folder, "--strict", "--json")
    assert_strict_fails(rc, err, folder)


def test_view_folder(capsys, folder, tmp_path):
    out_rrd = tmp_path / "x.rrd"
    rc, out, err = run(capsys, "view", folder, "--out", out_rrd)
    assert rc == 0 and out.startswith(f"wrote {out_rrd}: 2 trial(s)")
    assert_reports_skipped(err, folder, 4)
    roots = {e.split("/")[1] for e in read_recording(out_rrd) if e.startswith("world/")
             and "/markers" in e}
    assert roots == {Path(n).stem for n in GOOD}
    rc, _, err = run(capsys, "view", folder, "--out", tmp_path / "y.rrd", "--strict")
    assert_strict_fails(rc, err, folder)
    rc, _, err = run(capsys, "view", folder / BAD[0], folder / BAD[1], "--out", tmp_path / "z.rrd")
    assert rc == 2 and len(err.strip().splitlines()) == 1 and not (tmp_path / "z.rrd").exists()


def test_view_single_damaged_file_is_one_line(capsys, folder, tmp_path):
    rc, _, err = run(capsys, "view", folder / BAD[0], "--out", tmp_path / "b.rrd")
    assert rc == 2 and err.strip().splitlines() == [err.strip()]
    assert err.startswith(f"gaitdrake: error: {folder / BAD[0]}: not a readable C3D file")


# ----------------------------------------------------------------------------- training


@pytest.fixture(scope="module")
def train_folder(tmp_path_factory, trials) -> Path:
    """Four good trials (subjects s0-s3; s1 in a TRC file, which names no subject) and the
    two damaged files."""
    root = _folder(tmp_path_factory.mktemp("train"), trials)
    write_c3d(root / "s2.c3d", trials[2])
    write_c3d(root / "s3.c3d", trials[3])
    return root


def test_training_data_skips_the_damaged_file(train_folder, trials, capsys):
    """The loader training and evaluation use (vae.run.load_data): the good trials, the damaged
    ones named on stderr."""
    batch = mocap.read_batch([train_folder])
    assert [t.subject for t in batch.trials] == ["s0", "", "s2", "s3"]  # s1.trc: no subject
    assert_reports_skipped(capsys.readouterr().err, train_folder, 6)


def _files_cfg(paths):
    t = {"batch_size": 2, "lr": 3e-3, "stages": [{"length": 8, "epochs": 1}], "eval_length": 8,
         "workers": 0, "batches_per_epoch": 2, "val_windows": 2, "test_windows": 2}
    return C.from_dict({"seed": 3, "model": {"kind": "kinematic", **TINY}, "train": t,
                        "data": {"source": "files", "paths": [str(p) for p in paths],
                                 "split": [0.5, 0.25, 0.25], "stride": 6}})


def test_training_on_a_folder_with_a_damaged_file(train_folder, tmp_path, capsys):
    """A run whose data folder holds the damaged files trains on the good ones: its data are
    those of the good files alone, and a tiny run completes."""
    cfg = _files_cfg([train_folder])
    got = R.load_data(cfg)
    assert_reports_skipped(capsys.readouterr().err, train_folder, 6)
    good = sorted(f for f in train_folder.iterdir() if f.name not in BAD)
    ref = R.load_data(_files_cfg(good))
    assert capsys.readouterr().err == ""
    for a, b in zip(got, ref):
        assert [p.subject for p in a] == [p.subject for p in b] and len(a) > 0
        for pa, pb in zip(a, b):
            np.testing.assert_array_equal(pa.mask, pb.mask)
    result = T.train(cfg, tmp_path / "run", progress=False, finalize=False)
    assert np.isfinite(result["val_rmse_cm"])
    rows, _ = read_metrics(tmp_path / "run" / "metrics.jsonl")
    assert sum(r["kind"] == "train" for r in rows) == 2  # batches_per_epoch, one epoch
    assert "bad.c3d" in capsys.readouterr().err
    rc, out, err = run(capsys, "evaluate", tmp_path / "run", "--data", train_folder, "--json")
    assert rc == 0 and json.loads(out)["windows"] > 0
    assert_reports_skipped(err, train_folder, 6)
    rc, out, err = run(capsys, "evaluate", tmp_path / "run", "--data", *(train_folder / n for n in BAD))
    assert rc == 2 and out == "" and err.startswith("gaitdrake: error: none of the 2 inputs")
    assert len(err.strip().splitlines()) == 1
    rc, out, err = run(capsys, "evaluate", tmp_path / "run", "--data", train_folder, "--strict")
    assert rc == 2 and out == "" and "bad.c3d" in err


def test_train_strict_refuses_a_folder_with_a_damaged_file(train_folder, tmp_path, capsys):
    """`gaitdrake train --strict`: any unusable data file ends the command before training."""
    cfg_file = tmp_path / "run.toml"
    cfg_file.write_text(C.dumps(_files_cfg([train_folder])))
    rc, out, err = run(capsys, "train", "--config", cfg_file, "--out", tmp_path / "run", "--strict")
    assert rc == 2 and out == "" and "bad.c3d" in err
    assert not (tmp_path / "run" / "checkpoint.pt").exists()

"""The VAE on real recordings that carry only a subset of the model's markers (issue 24, item 2):
a tiny run trains on them, `gaitdrake evaluate` scores them, and the absent markers are masked
everywhere: the encoder's input mask is False for them, they get no per-marker score, they
change neither the posterior mean nor the reconstruction of the markers that are there, and the
window RMSE is the RMSE over the present markers alone.

The references are the recordings' own marker lists: the ISB trial lacks the thigh and tibia
wands (LTHI RTHI LTIB RTIB), the OpenSim gait2392 trial the lateral knee and ankle markers and
the trunk markers (LKNE RKNE LANK RANK C7 T10 CLAV).
"""
from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
import torch

from gaitdrake.body.skeleton import MARKERS
from gaitdrake.cli import main as cli
from gaitdrake.data.dataset import WindowDataset, prepare
from gaitdrake.io.mocap import read_trial
from gaitdrake.io.records import read_metrics
from gaitdrake.vae import config as C
from gaitdrake.vae import run as R
from gaitdrake.vae import train as T
from gaitdrake.vae.model import GaitVAE

from real_data import REAL, needs
from test_model import TINY

ABSENT = {"2014001_C5_01.c3d": ("LTHI", "RTHI", "LTIB", "RTIB"),
          "subject01_walk1.trc": ("LKNE", "RKNE", "LANK", "RANK", "C7", "T10", "CLAV")}
FILES = tuple(ABSENT)
LENGTH = 8  # frames per window (training and evaluation)

pytestmark = needs(*FILES)


def _cfg():
    t = {"batch_size": 4, "lr": 3e-3, "stages": [{"length": LENGTH, "epochs": 1}],
         "eval_length": LENGTH, "workers": 0, "batches_per_epoch": 2, "val_windows": 4,
         "test_windows": 4}
    return C.from_dict({"seed": 3, "model": {"kind": "kinematic", **TINY}, "train": t,
                        "data": {"source": "files", "paths": [str(REAL / f) for f in FILES],
                                 "split": [0.5, 0.25, 0.25], "stride": LENGTH}})


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A tiny kinematic run trained (2 iterations) on one of the two recordings."""
    cfg = _cfg()
    train, val, test = R.load_data(cfg)
    assert len(train) == 1 and len(val) == 1 and not test
    out = tmp_path_factory.mktemp("vae_real") / "run"
    result = T.train(cfg, out, progress=False, finalize=False)
    rows, _ = read_metrics(out / "metrics.jsonl")
    losses = [r["loss"] for r in rows if r["kind"] == "train"]
    assert len(losses) == 2 and all(math.isfinite(v) for v in losses), losses
    assert math.isfinite(result["val_rmse_cm"])
    return out


def _present(name: str) -> np.ndarray:
    """[20] bool: the model markers the recording has, from its marker list (the reference)."""
    return np.array([m not in ABSENT[name] for m in MARKERS])


@pytest.mark.parametrize("name", FILES)
def test_trial_marks_exactly_the_absent_markers(name):
    """read_trial keeps every present model marker valid throughout (so the expected mask of
    every window is the recording's marker pattern) and lacks exactly the absent ones."""
    trial = read_trial(REAL / name)
    assert sorted(m for m in MARKERS if m not in trial.marker_names) == sorted(ABSENT[name])
    assert trial.mask.all()
    (p,) = prepare([trial], dt=_cfg().model.dt)
    np.testing.assert_array_equal(p.mask, np.broadcast_to(_present(name), p.mask.shape))


@pytest.mark.parametrize("name", FILES)
def test_evaluate_scores_only_the_present_markers(run_dir, name, capsys, monkeypatch):
    """`gaitdrake evaluate RUN --data FILE --json`: finite RMSE over windows; the encoder sees
    the trial's mask; absent markers get no per-marker score; each window's RMSE is the RMSE
    over the present markers recomputed here from the model's reconstruction; no
    RuntimeWarning (an absent marker is no empty-slice accident)."""
    seen = []
    encode = GaitVAE.encode

    def spy(self, x, xdot, mask, c=None):
        seen.append(mask.clone())
        return encode(self, x, xdot, mask, c)

    monkeypatch.setattr(GaitVAE, "encode", spy)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rc = cli.main(["evaluate", str(run_dir), "--data", str(REAL / name), "--json"])
    # an absent marker is an expected input, not a numerical accident: no warning on stderr
    assert not [w for w in caught if issubclass(w.category, RuntimeWarning)], \
        [str(w.message) for w in caught]
    out = capsys.readouterr()
    assert rc == 0, out.err
    s = json.loads(out.out)
    assert s["windows"] > 10 and s["diverged"] == 0 and s["window_frames"] == LENGTH
    assert math.isfinite(s["rmse_cm_mean"]) and s["rmse_cm_mean"] > 0
    present = _present(name)
    for m, ok in zip(MARKERS, present):
        v = s["per_marker_rmse_cm"][m]
        assert (v is None) if not ok else (v is not None and math.isfinite(v)), (m, v)

    masks = torch.cat(seen)  # the encoder's input masks, window after window
    assert masks.shape == (s["windows"], LENGTH, len(MARKERS))
    np.testing.assert_array_equal(masks.numpy(), np.broadcast_to(present, masks.shape))

    model, cfg, _ = R.load_model(run_dir)
    (p,) = prepare([read_trial(REAL / name)], dt=cfg.model.dt)
    ds = WindowDataset([p], LENGTH, LENGTH)
    assert [(q["start"]) for q in s["per_sequence"]] == [w[1] for w in ds.windows]
    batch = R.collate([ds[i] for i in range(len(ds))])
    with torch.no_grad():
        dec, _, _ = model(batch, None, sample=False)
    d2 = ((dec.x_hat.double() - batch["x"]) ** 2).sum(-1)[:, :, present].numpy()
    ref = 100 * np.sqrt(d2.mean(axis=(1, 2)))
    got = np.array([q["rmse_cm"] for q in s["per_sequence"]], float)
    np.testing.assert_allclose(got, ref, rtol=1e-5)


@pytest.mark.parametrize("name", FILES)
def test_absent_markers_change_nothing_present_ones_do(run_dir, name):
    """Garbage written into the absent markers' positions and velocities leaves the posterior
    mean and the reconstruction of the present markers as they were; moving one present marker
    changes the posterior mean (the encoder uses what is there)."""
    model, cfg, _ = R.load_model(run_dir)
    (p,) = prepare([read_trial(REAL / name)], dt=cfg.model.dt)
    ds = WindowDataset([p], LENGTH, LENGTH)
    batch = R.collate([ds[i] for i in range(min(len(ds), 6))])
    present = torch.from_numpy(_present(name))
    with torch.no_grad():
        dec, mu, _ = model(batch, None, sample=False)
        junk = dict(batch, x=batch["x"] + 5.0 * (~present)[:, None],
                    xdot=batch["xdot"] - 3.0 * (~present)[:, None])
        dec2, mu2, _ = model(junk, None, sample=False)
        j = int(np.flatnonzero(present)[0])
        moved = batch["x"].clone()
        moved[:, :, j] += torch.tensor([0.05, -0.04, 0.03], dtype=moved.dtype)
        _, mu3, _ = model(dict(batch, x=moved), None, sample=False)
    torch.testing.assert_close(mu2, mu)
    torch.testing.assert_close(dec2.x_hat[:, :, present], dec.x_hat[:, :, present])
    assert (mu3 - mu).norm() > 1e-4 * mu.norm()

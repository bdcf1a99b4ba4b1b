"""Evaluation at the length that matters (gaitdrake.vae.evaluate, `gaitdrake evaluate --window-s /
--whole`, `gaitdrake synthesize`): windows of any length and whole trials, a diverged window or
sample counted and scored up to its divergence, never raised, on a tiny trained run at 20 ms."""
import json
import math
import re
import shutil

import numpy as np
import pytest
import torch

from gaitdrake.cli import train as cli_train
from gaitdrake.cli.main import main
from gaitdrake.data.dataset import prepare, split_by_subject
from gaitdrake.errors import DivergenceError
from gaitdrake.io.c3d import write_c3d
from gaitdrake.io.mocap import read_trials
from gaitdrake.io.records import Rollout
from gaitdrake.vae import config as C
from gaitdrake.vae import run as R
from gaitdrake.vae import train as T
from gaitdrake.vae.evaluate import (add_length_metrics, evaluate_run, evaluate_windows, summary,
                                    synthesize, synthesize_samples)
from gaitdrake.vae.loss import rmse_cm

from test_model import make_trials
from test_train import tiny_cfg

DT = 0.02
# the keys `gaitdrake evaluate --json` documents (gaitdrake.cli.train, vae.evaluate.summary)
EVALUATE_KEYS = {"windows", "diverged", "rmse_cm_mean", "rmse_cm_sd", "rmse_to_divergence_cm_mean",
                 "rmse_to_divergence_cm_sd", "frames_simulated_fraction", "per_marker_rmse_cm",
                 "n_windows", "failed_windows", "window_frames", "dt", "per_sequence", "divergences"}
SEQUENCE_KEYS = {"source", "start", "frames", "rmse_cm", "rmse_to_divergence_cm", "diverged_step"}
DIVERGENCE_KEYS = {"source", "start", "frames", "step", "time_s", "reason"}
SAMPLE_KEYS = {"name", "frames", "diverged", "step", "time_s", "reason", "pelvis_z_min_m", "npz",
               "c3d"}
BLOCK_KEYS = {"rmse_cm_mean", "rmse_cm_sd", "windows", "diverged", "rmse_to_divergence_cm_mean",
              "rmse_to_divergence_cm_sd", "frames_simulated_fraction", "window_frames"}


def cfg20():
    cfg = tiny_cfg("physics", stages=[{"length": 4, "epochs": 1}], eval_length=6, batches_per_epoch=1)
    return C.from_dict(C.merge(C.to_dict(cfg), {"model": {"dt": DT}}))


@pytest.fixture(scope="module")
def data(skeleton):
    return split_by_subject(prepare(make_trials(skeleton), dt=DT), (0.5, 0.25, 0.25))


@pytest.fixture(scope="module")
def run(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("lengths") / "run"
    T.train(cfg20(), out, data=data, progress=False)
    return out


@pytest.fixture(scope="module")
def long_c3d(skeleton, tmp_path_factory):
    """A 3 s walking-like trial the model never saw (150 frames at 20 ms)."""
    trial = make_trials(skeleton, n_subjects=1, seconds=3.0, seed=5)[0]
    return write_c3d(tmp_path_factory.mktemp("trials") / "long.c3d", trial)


@pytest.fixture(scope="module")
def huge(run):
    """The run with every joint torque at its limit whatever the state (the controller's last
    bias saturating its tanh): at 20 ms the body crashes a foot > 5 cm into the ground
    within the 3 s trial."""
    out = run.with_name("huge")
    shutil.copytree(run, out)
    ck = torch.load(out / R.CHECKPOINT, weights_only=False)
    last = [k for k in ck["model"] if k.startswith("controller.policy.") and k.endswith(".bias")][-1]
    ck["model"][last].fill_(5.0)
    torch.save(ck, out / R.CHECKPOINT)
    return out


def test_window_s_and_whole_give_the_documented_windows_and_keys(run, long_c3d, tmp_path):
    default = evaluate_run(run, [long_c3d], progress=False)
    same = evaluate_run(run, [long_c3d], window_s=6 * DT, progress=False)  # = eval_length
    assert default["window_frames"] == same["window_frames"] == 6 and default["windows"] == 25
    assert same["rmse_cm_mean"] == default["rmse_cm_mean"] and same["windows"] == default["windows"]
    one_s = evaluate_run(run, [long_c3d], window_s=1.0, progress=False)
    assert one_s["window_frames"] == 50 and one_s["windows"] == 3  # 150 frames, no overlap
    assert [s["start"] for s in one_s["per_sequence"]] == [0, 50, 100]
    strided = evaluate_run(run, [long_c3d], window_s=1.0, stride_s=0.5, progress=False)
    assert [s["start"] for s in strided["per_sequence"]] == [0, 25, 50, 75, 100]
    # every window that simulated is scored, equal to the batch's own RMSE
    assert strided["per_sequence"][2]["rmse_cm"] == pytest.approx(one_s["per_sequence"][1]["rmse_cm"],
                                                                   rel=1e-4)
    path = tmp_path / "whole.json"
    assert main(["evaluate", str(run), "--data", str(long_c3d), "--whole", "--json",
                 "--out", str(path)]) == 0
    whole = json.loads(path.read_text())
    assert set(whole) == EVALUATE_KEYS and set(one_s) == EVALUATE_KEYS
    assert whole["window_frames"] is None and whole["windows"] == 1 and whole["dt"] == DT
    assert [s["frames"] for s in whole["per_sequence"]] == [150]
    assert set(whole["per_sequence"][0]) == SEQUENCE_KEYS
    assert whole["windows"] == whole["n_windows"] + whole["diverged"]
    documented = re.findall(r"[a-z_0-9]+", cli_train.EVALUATE_KEYS)
    assert EVALUATE_KEYS | SEQUENCE_KEYS | DIVERGENCE_KEYS <= set(documented)


def test_bad_window_options_are_one_line_errors(run, long_c3d, capsys):
    for args in (["--window-s", "0.03"], ["--window-s", "5"], ["--whole", "--stride-s", "0.5"],
                 ["--window-s", "1", "--stride-s", "0.001"]):
        assert main(["evaluate", str(run), "--data", str(long_c3d), *args]) == 2, args
        err = capsys.readouterr().err.strip()
        assert err.startswith("gaitdrake") and "\n" not in err and "Traceback" not in err, (args, err)


def test_a_diverged_whole_trial_is_counted_and_scored_up_to_its_divergence(huge, long_c3d, tmp_path):
    path = tmp_path / "ev.json"
    assert main(["evaluate", str(huge), "--data", str(long_c3d), "--whole", "--json",
                 "--out", str(path)]) == 0
    ev = json.loads(path.read_text())
    assert (ev["windows"], ev["diverged"], ev["n_windows"]) == (1, 1, 0)
    assert ev["rmse_cm_mean"] is None and ev["rmse_cm_sd"] is None  # none simulated throughout
    (d,) = ev["divergences"]
    assert set(d) == DIVERGENCE_KEYS and 0 < d["step"] < 149
    assert d["reason"].startswith(f"step {d['step']}, ") and "batch element" not in d["reason"]
    assert d["time_s"] == pytest.approx(d["step"] * DT)
    assert ev["frames_simulated_fraction"] == pytest.approx((d["step"] + 1) / 150)
    assert ev["per_sequence"][0]["diverged_step"] == d["step"]
    # reference: the same posterior mean decoded over only the frames before the divergence
    # (a rollout that never reaches the failing step), scaled to those frames
    k = d["step"] + 1
    model, cfg, _ = R.load_model(huge)
    item = R.WholeTrials(prepare(read_trials(long_c3d), dt=DT))[0]
    batch = R.collate([item])
    with torch.no_grad(), R.make_physics(cfg, R.Dist()) as ph:
        mu, _ = model.encode(batch["x"], batch["xdot"], batch["mask"])
        x, mask = batch["x"][:, :k], batch["mask"][:, :k]
        dec = model.decode(mu, k, ph, x, mask)
    ref = float(rmse_cm(x, dec.x_hat, mask)[0])
    assert ev["rmse_to_divergence_cm_mean"] == pytest.approx(ref, rel=1e-4)
    assert ev["per_sequence"][0]["rmse_to_divergence_cm"] == pytest.approx(ref, rel=1e-4)


class DivergesAt:
    """A Physics whose gradient-free step diverges at step `t` for a batch holding state `x`."""

    def __init__(self, physics, t, x):
        self.physics, self.t, self.x = physics, t, x

    def __getattr__(self, name):
        return getattr(self.physics, name)

    def step_array(self, x, u, *, t=0):
        if t == self.t and np.any(np.abs(np.asarray(x) - self.x).max(axis=-1) < 1e-9):
            raise DivergenceError(f"step {t}, batch element 0: injected")
        return self.physics.step_array(x, u, t=t)


class Recorder:
    """A Physics that keeps the states of every gradient-free step it takes."""

    def __init__(self, physics):
        self.physics, self.states = physics, []

    def __getattr__(self, name):
        return getattr(self.physics, name)

    def step_array(self, x, u, *, t=0):
        self.states.append((t, np.array(x)))
        return self.physics.step_array(x, u, t=t)


def test_one_window_diverging_inside_a_batch_leaves_its_batch_mates_unchanged(run, data):
    model, cfg, _ = R.load_model(run)
    ds = R.windows(data[0] + data[1] + data[2], 20, cfg)
    assert len(ds) > cfg.train.batch_size  # a batch of several windows, and another
    with R.make_physics(cfg, R.Dist()) as ph:
        rec = Recorder(ph)
        ok = evaluate_windows(model, cfg, ds, rec)
        target = next(x for t, x in rec.states if t == 7)[1]  # window 1's state at step 7
        ev = evaluate_windows(model, cfg, ds, DivergesAt(ph, 7, target))
    assert ok["failed"] == 0 and ev["failed"] == 1
    assert ev["diverged"] == [{"trial": ok["windows"][1][0], "start": ok["windows"][1][1],
                               "frames": 20, "step": 7, "reason": "step 7, injected"}]
    assert ev["windows"] == ok["windows"][:1] + ok["windows"][2:]
    np.testing.assert_allclose(ev["rmse_cm"], ok["rmse_cm"][:1] + ok["rmse_cm"][2:], rtol=1e-9)
    assert ev["all_windows"] == ok["windows"] and ev["frames_simulated"][1] == 8
    assert ev["frames_simulated"][:1] + ev["frames_simulated"][2:] == [20] * (len(ds) - 1)
    # scored over frames 0..7 only: not the full window's score
    assert not math.isclose(ev["rmse_to_divergence_cm"][1], ok["rmse_cm"][1], rel_tol=1e-3)
    s = summary(ev)
    assert (s["windows"], s["diverged"], s["n_windows"]) == (len(ds), 1, len(ds) - 1)
    assert s["rmse_cm_mean"] == pytest.approx(np.mean(ev["rmse_cm"]), rel=1e-12)
    assert s["rmse_to_divergence_cm_mean"] == pytest.approx(np.mean(ev["rmse_to_divergence_cm"]),
                                                            rel=1e-12)


def test_diverged_samples_are_written_up_to_their_divergence(huge, skeleton, tmp_path, capsys):
    out = tmp_path / "syn"
    assert main(["synthesize", str(huge), "--n", "4", "--frames", "150", "--out", str(out),
                 "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    documented = re.findall(r"[a-z_0-9]+", cli_train.SYNTHESIZE_KEYS)
    assert set(rep) | SAMPLE_KEYS <= set(documented)
    assert rep["n"] == 4 and rep["frames"] == 150 and rep["dt"] == DT
    bad = [s for s in rep["samples"] if s["diverged"]]
    assert bad and rep["diverged"] == len(bad) and all(set(s) == SAMPLE_KEYS for s in rep["samples"])
    for s in rep["samples"]:
        frames = s["step"] + 1 if s["diverged"] else 150
        assert s["frames"] == (frames if frames >= 2 else 0)
        if s["frames"]:
            x = Rollout.load(s["npz"]).x
            assert x.shape == (frames, 42) and s["pelvis_z_min_m"] == x[:, skeleton.layout.base_xyz_q[2]].min()
            assert main(["data", "inspect", s["c3d"]]) == 0
            assert f"{frames} frames" in capsys.readouterr().out
    # the frames before a divergence are the rollout's: the same draws over fewer frames
    longest = max((s for s in bad if s["frames"] > 2), key=lambda s: s["frames"], default=None)
    assert longest is not None, rep
    short = synthesize_samples(huge, 4, tmp_path / "short", frames=longest["frames"])
    again = next(s for s in short["samples"] if s["name"] == longest["name"])
    assert not again["diverged"]
    np.testing.assert_allclose(Rollout.load(again["npz"]).x, Rollout.load(longest["npz"]).x,
                               rtol=0, atol=1e-9)
    # the strict form raises after writing, naming every diverged sample
    with pytest.raises(DivergenceError, match=f"^{len(bad)} of 4 samples diverged") as e:
        synthesize(huge, 4, tmp_path / "strict", frames=150)
    assert all(f"{s['name']} (step {s['step']}, " in str(e.value) for s in bad)


def test_length_metrics_join_the_runs_metrics(run, data):
    before = json.loads((run / "metrics.json").read_text())
    blocks = add_length_metrics(run, seconds=(0.4,), data=data)
    after = json.loads((run / "metrics.json").read_text())
    assert set(blocks) == {"test_0.4s", "test_whole"}
    for name, b in blocks.items():
        assert set(b) == BLOCK_KEYS and after[name] == b, name
    assert after["test_rmse_cm_mean"] == before["test_rmse_cm_mean"]
    assert blocks["test_0.4s"]["window_frames"] == 20 and blocks["test_whole"]["window_frames"] is None
    assert blocks["test_whole"]["windows"] == len(data[2])
    # the eval_length windows scored the same way give the metrics' own test RMSE
    same = add_length_metrics(run, seconds=(6 * DT,), whole=False, data=data)[f"test_{6 * DT:g}s"]
    assert same["rmse_cm_mean"] == pytest.approx(before["test_rmse_cm_mean"], rel=1e-6)
    assert same["windows"] == before["test_windows"] + before["test_failed_windows"]

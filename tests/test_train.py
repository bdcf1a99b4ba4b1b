"""gaitdrake.vae.train / evaluate / cli.train: optimisation lowers the loss, resume is exact,
two gloo ranks give the one-process gradients, evaluate and synthesize on a tiny trained run."""
import json
import os
import socket

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from gaitdrake.body.skeleton import MarkerKinematics
from gaitdrake.cli.main import main
from gaitdrake.data.dataset import prepare, split_by_subject
from gaitdrake.errors import ConfigError, DivergenceError
from gaitdrake.io.c3d import write_c3d
from gaitdrake.io.records import Rollout, read_metrics
from gaitdrake.physics.bridge import Physics
from gaitdrake.vae import config as C
from gaitdrake.vae import run as R
from gaitdrake.vae import train as T
from gaitdrake.vae.evaluate import evaluate_run, evaluate_windows, synthesize
from gaitdrake.vae.loss import LearnedNoise
from gaitdrake.vae.model import GaitVAE
from gaitdrake.viz.recording import read_recording

from test_model import TINY, assert_close_f32, make_trials


def tiny_cfg(kind="kinematic", **train):
    t = {"batch_size": 4, "lr": 3e-3, "stages": [{"length": 8, "epochs": 2}, {"length": 12, "epochs": 1}],
         "eval_length": 12, "workers": 0, "batches_per_epoch": 2, "val_windows": 4, "test_windows": 4}
    t.update(train)
    return C.from_dict({"seed": 3, "model": {"kind": kind, **TINY}, "train": t, "data": {"stride": 6}})


@pytest.fixture(scope="module")
def data(skeleton):
    return split_by_subject(prepare(make_trials(skeleton)), (0.5, 0.25, 0.25))


def _batch(data, length=6, n=4):
    ds = R.windows(data[0], length, tiny_cfg())
    return R.collate([ds[i] for i in range(n)])


@pytest.mark.parametrize("kind", ["kinematic", "physics"])
def test_a_few_steps_lower_the_loss_deterministically(data, kind):
    cfg = tiny_cfg(kind)
    batch = _batch(data, length=4 if kind == "physics" else 8)

    def run():
        torch.manual_seed(0)
        model = GaitVAE(cfg.model)
        noise = LearnedNoise(cfg.loss.sigma_x, cfg.loss.sigma_xdot)
        opt = torch.optim.Adam(model.parameters(), lr=3e-3)
        losses = []
        with Physics(workers=0) as ph:
            for it in range(6):
                # same noise every step: the decrease is the optimiser's, not the draw's
                terms = T.compute_gradients(model, noise, batch, cfg, ph, 0, R.Dist())
                losses.append(terms["loss"])
                opt.step()
        return losses

    a, b = run(), run()
    assert a == b
    assert a[-1] < a[0] - 0.05 * abs(a[0])


def test_resume_continues_identically(data, tmp_path):
    """Under a cosine learning-rate schedule, which must continue where it stopped."""
    cfg = tiny_cfg(lr_schedule="cosine", lr_final=0.2)
    T.train(cfg, tmp_path / "straight", data=data, progress=False, finalize=False)
    assert T.train(cfg, tmp_path / "split", data=data, progress=False, finalize=False,
                   stop_after_epochs=1)
    ck = torch.load(tmp_path / "split" / R.CHECKPOINT, weights_only=False)
    assert ck["position"]["global_epoch"] == 1 and not ck["position"]["done"]
    with pytest.raises(FileExistsError):
        T.train(cfg, tmp_path / "split", data=data, progress=False)
    T.train(cfg, tmp_path / "split", data=data, progress=False, finalize=False, resume=True)
    a = torch.load(tmp_path / "straight" / R.CHECKPOINT, weights_only=False)
    b = torch.load(tmp_path / "split" / R.CHECKPOINT, weights_only=False)
    assert a["position"]["iteration"] == b["position"]["iteration"] == 6
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k
    la = (tmp_path / "straight" / "metrics.jsonl").read_text()
    lb = (tmp_path / "split" / "metrics.jsonl").read_text()
    strip = lambda s: [{k: v for k, v in json.loads(ln).items() if k != "seconds"} for ln in s.splitlines()]  # noqa: E731
    assert strip(la) == strip(lb)
    lrs = [r["lr"] for r in strip(la) if r["kind"] == "train"]
    assert lrs[0] == pytest.approx(3e-3) and lrs[-1] == pytest.approx(0.2 * 3e-3)
    assert all(a > b for a, b in zip(lrs, lrs[1:]))


def test_init_from_starts_a_new_run_from_another_runs_weights(data, tmp_path):
    """Fine-tuning: at a vanishing learning rate the new run ends where the source ended; from
    scratch it does not. Another model config, or no checkpoint, is a ConfigError."""
    T.train(tiny_cfg(), tmp_path / "a", data=data, progress=False, finalize=False)
    src = torch.load(tmp_path / "a" / R.CHECKPOINT, weights_only=False)["model"]
    for name, init in (("b", str(tmp_path / "a")), ("c", "")):
        T.train(tiny_cfg(lr=1e-12, init_from=init), tmp_path / name, data=data, progress=False,
                finalize=False)
    b = torch.load(tmp_path / "b" / R.CHECKPOINT, weights_only=False)["model"]
    c = torch.load(tmp_path / "c" / R.CHECKPOINT, weights_only=False)["model"]
    assert all(torch.allclose(b[k], v, atol=1e-9) for k, v in src.items())
    assert not all(torch.allclose(c[k], v, atol=1e-3) for k, v in src.items())
    other = C.from_dict({**C.to_dict(tiny_cfg(init_from=str(tmp_path / "a"))),
                         "model": {"kind": "kinematic", **TINY, "z_dim": 5}})
    with pytest.raises(C.ConfigError, match="differs in \\['z_dim'\\]"):
        T.train(other, tmp_path / "d", data=data, progress=False, finalize=False)
    with pytest.raises(C.ConfigError, match="no checkpoint"):
        T.train(tiny_cfg(init_from=str(tmp_path / "nowhere")), tmp_path / "e", data=data,
                progress=False, finalize=False)


def test_learning_rate_schedules():
    const = tiny_cfg().train
    assert [T.learning_rate(const, i, 11) for i in (0, 5, 10)] == [3e-3] * 3
    cos = tiny_cfg(lr_schedule="cosine", lr_final=0.1).train
    lr = [T.learning_rate(cos, i, 11) for i in range(11)]
    assert lr[0] == pytest.approx(3e-3) and lr[10] == pytest.approx(3e-4)
    assert lr[5] == pytest.approx(3e-3 * (0.1 + 0.9 * 0.5))  # halfway down the cosine
    assert T.learning_rate(cos, 15, 11) == pytest.approx(3e-4)  # past the plan: stays at the end
    with pytest.raises(C.ConfigError, match="lr_schedule"):
        C.validate(tiny_cfg(lr_schedule="step"))
    with pytest.raises(C.ConfigError, match="lr_final"):
        C.validate(tiny_cfg(lr_final=1.5))


def test_loss_weights_are_validated():
    base = {"seed": 3, "model": {"kind": "physics", **TINY}, "train": {"stages": [{"length": 8, "epochs": 1}]}}
    with pytest.raises(C.ConfigError, match=r"\[loss\] w_vgrf"):
        C.from_dict({**base, "loss": {"w_vgrf": -1.0}})
    with pytest.raises(C.ConfigError, match=r"\[loss\] vgrf_max"):
        C.from_dict({**base, "loss": {"vgrf_max": 0.0}})
    assert C.from_dict({**base, "loss": {"w_vgrf": 3.0}}).loss.w_vgrf == 3.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank_gradients(rank, world, port, batch, cfg_dict, out):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(world))

    d = R.init_distributed()
    cfg = C.from_dict(cfg_dict)
    torch.manual_seed(0)
    model = GaitVAE(cfg.model)
    noise = LearnedNoise(cfg.loss.sigma_x, cfg.loss.sigma_xdot)
    with Physics(workers=0) as ph:
        T.compute_gradients(model, noise, _shard(batch, rank, world), cfg, ph, 5, d)
    if rank == 0:
        torch.save({n: p.grad.clone() for n, p in model.named_parameters()}, out)
    dist.destroy_process_group()


def _shard(batch: dict, rank: int, world: int) -> dict:
    B = batch["x"].shape[0]
    return {k: v[rank * B // world:(rank + 1) * B // world] for k, v in batch.items()}


def _one_process_gradients(cfg, batch) -> dict:
    torch.manual_seed(0)
    model = GaitVAE(cfg.model)
    with Physics(workers=0) as ph:
        T.compute_gradients(model, LearnedNoise(0.01, 0.1), batch, cfg, ph, 5, R.Dist())
    return {n: p.grad.clone() for n, p in model.named_parameters()}


def test_two_gloo_ranks_equal_one_process(data, tmp_path):
    """The averaged gradients of two ranks, each on half the batch, are the gradients of the
    whole batch in one process, to float32 summation order (assert_close_f32, per tensor).
    What a wrong all-reduce would leave differs by a fraction of each tensor's norm: rank 0's
    own half-batch gradients (no reduction), or their sum over ranks (no division by the world
    size); the same criterion rejects both here."""
    cfg = tiny_cfg("physics")
    batch = _batch(data, length=3, n=4)
    batch = {k: v for k, v in batch.items() if torch.is_tensor(v)}
    out = tmp_path / "grads.pt"
    mp.spawn(_rank_gradients, args=(2, _free_port(), batch, C.to_dict(cfg), str(out)), nprocs=2)
    two = torch.load(out)
    one = _one_process_gradients(cfg, batch)
    nonzero = [n for n, g in one.items() if g.abs().max() > 0]
    assert len(nonzero) > 10
    for n, g in one.items():
        assert_close_f32(two[n], g, msg=n)
    half = _one_process_gradients(cfg, _shard(batch, 0, 2))
    for wrong in (half, {n: 2 * g for n, g in one.items()}):
        rejected = [n for n in nonzero if _differs(wrong[n], one[n])]
        assert len(rejected) >= 0.9 * len(nonzero), sorted(set(nonzero) - set(rejected))


def _differs(a, b) -> bool:
    try:
        assert_close_f32(a, b)
    except AssertionError:
        return True
    return False


def test_evaluate_and_synthesize_on_a_tiny_run(data, skeleton, tmp_path):
    cfg = tiny_cfg("physics", stages=[{"length": 4, "epochs": 1}], eval_length=6, batches_per_epoch=1)
    run = tmp_path / "run"
    res = T.train(cfg, run, data=data, progress=False)
    m = json.loads((run / "metrics.json").read_text())
    assert m["test_rmse_cm_mean"] == pytest.approx(res["test_rmse_cm_mean"]) and m["test_rmse_cm_mean"] > 0
    assert set(m["per_marker_rmse_cm"]) >= {"LASI", "RTOE"} and m["budget"]["iterations"] == 1
    for f in ("config.toml", "loss.png", "markers.png", "reconstructions/test_00.npz"):
        assert (run / f).exists(), f
    rec = Rollout.load(run / "reconstructions" / "test_00.npz")
    assert rec.measured is not None and rec.x.shape == (6, 42) and rec.u.shape == (5, 15)
    # evaluate on a file the model never saw (a held-out trial written as C3D)
    c3d = write_c3d(tmp_path / "unseen.c3d", data[2][0].trial)
    ev_path = tmp_path / "ev.json"
    ev = evaluate_run(run, [c3d], progress=False)
    assert ev["n_windows"] >= 1 and np.isfinite(ev["rmse_cm_mean"]) and ev["per_sequence"]
    assert main(["evaluate", str(run), "--data", str(c3d), "--json", "--out", str(ev_path)]) == 0
    assert json.loads(ev_path.read_text())["n_windows"] == ev["n_windows"]
    assert main(["synthesize", str(run), "--n", "2", "--frames", "5", "--out", str(tmp_path / "syn")]) == 0
    r = Rollout.load(tmp_path / "syn" / "sample_01.npz")
    assert r.x.shape == (5, 42) and np.all(np.isfinite(r.x))
    fk = MarkerKinematics(skeleton)
    np.testing.assert_allclose(r.markers[-1], fk.positions(r.x[-1, :21]), atol=1e-9)
    assert (tmp_path / "syn" / "sample_01.c3d").exists()
    assert main(["evaluate", str(tmp_path / "nope"), "--data", str(c3d)]) == 2
    # a diverging sample: the others are written (the same draws), the error names it
    bad_x0 = Rollout.load(tmp_path / "syn" / "sample_01.npz").x[0]
    with R.make_physics(cfg, R.Dist()) as ph, pytest.raises(DivergenceError) as e:
        synthesize(run, 3, tmp_path / "s3", frames=5, physics=DivergesFrom(ph, bad_x0))
    assert str(e.value).startswith("1 of 3 samples diverged") and "sample_01 (step 3, injected)" in str(e.value)
    for i, written in enumerate([True, False, True]):
        assert (tmp_path / "s3" / f"sample_{i:02d}.npz").exists() == written
    again = Rollout.load(tmp_path / "s3" / "sample_00.npz")
    # the same draw, decoded alone: equal to the float32 rounding of the networks
    assert_close_f32(again.x, Rollout.load(tmp_path / "syn" / "sample_00.npz").x, msg="sample_00")


class DivergesFrom:
    """A Physics whose open-loop replay (simulate) diverges from one initial state."""

    def __init__(self, physics, x0):
        self.physics, self.x0 = physics, x0

    def __getattr__(self, name):
        return getattr(self.physics, name)

    def simulate(self, x0, u, *args, **kwargs):
        if np.any(np.abs(np.asarray(x0) - self.x0).max(axis=-1) < 1e-4):
            raise DivergenceError("step 3, batch element 0: injected")
        return self.physics.simulate(x0, u, *args, **kwargs)


def test_training_writes_recordings_at_the_chosen_interval(data, tmp_path):
    cfg = tiny_cfg("physics", stages=[{"length": 4, "epochs": 2}], eval_length=6,
                   batches_per_epoch=1, record_every=2)
    run = tmp_path / "run"
    T.train(cfg, run, data=data, progress=False, finalize=False)
    assert sorted(p.name for p in (run / "recordings").iterdir()) == ["epoch_002.rrd"]
    entities = read_recording(run / "recordings" / "epoch_002.rrd")
    assert any(k.startswith("/world/val_00/") or k.startswith("world/val_00/") for k in entities)
    assert any("training/" in k for k in entities)  # the loss curves so far


def test_config_rejects_unknown_scaling_and_unmatched_condition_statistics():
    with pytest.raises(ConfigError, match=r"\[model\] scaling"):
        C.from_dict({"model": {"scaling": "fitt"}})
    with pytest.raises(ConfigError, match=r"\[model\] condition_scale = \[\]: expected one value"):
        C.from_dict({"model": {"condition": ["cadence"], "condition_mean": [110.0]}})


def test_resume_refuses_a_different_config_and_accepts_the_same(data, tmp_path):
    cfg = tiny_cfg()
    run = tmp_path / "run"
    T.train(cfg, run, data=data, progress=False, finalize=False, stop_after_epochs=1)
    other = C.from_dict({**C.to_dict(cfg), "seed": 4})
    with pytest.raises(ConfigError, match="differs"):
        T.train(other, run, data=data, progress=False, finalize=False, resume=True)
    # the checkpoint's own config round-trips equal, and None means "the run's config"
    T.train(C.from_dict(C.to_dict(cfg)), run, data=data, progress=False, finalize=False,
            resume=True, stop_after_epochs=1)
    T.train(None, run, data=data, progress=False, finalize=False, resume=True)


def test_learn_sigma_trains_the_noise_and_fixed_sigma_does_not(data, tmp_path):
    for learn in (True, False):
        cfg = C.from_dict({**C.to_dict(tiny_cfg()), "loss": {"learn_sigma": learn}})
        T.train(cfg, tmp_path / str(learn), data=data, progress=False, finalize=False)
        ck = torch.load(tmp_path / str(learn) / R.CHECKPOINT, weights_only=False)
        log_sx = float(ck["noise"]["log_sigma_x"])
        moved = abs(log_sx - np.log(cfg.loss.sigma_x)) > 1e-3
        assert moved == learn, (learn, log_sx)


def test_truncating_metrics_on_resume_drops_a_torn_line_and_later_rows(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text('{"kind": "train", "iteration": 1}\n{"kind": "val", "iteration": 1}\n'
                    '{"kind": "train", "iteration": 2}\n{"kind": "train", "iteration": 3, "lo')
    T.truncate_metrics(path, 1)
    rows = [json.loads(ln) for ln in path.read_text().splitlines()]
    assert [(r["kind"], r["iteration"]) for r in rows] == [("train", 1), ("val", 1)]
    T.truncate_metrics(path, 0)
    assert path.read_text() == ""


def test_read_metrics_keeps_rows_and_counts_torn_lines(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text('{"kind": "train", "iteration": 1, "loss": 3.0}\n'
                    '[1, 2]\n'
                    '{"kind": "val"}\n'
                    '{"kind": "train", "iteration": 2, "lo\n')
    rows, bad = read_metrics(path)
    assert [(r["kind"], r["iteration"]) for r in rows] == [("train", 1)]
    assert bad == 3
    assert read_metrics(tmp_path / "missing.jsonl") == ([], 0)


def test_spike_guard_flags_norms_far_above_the_recent_median():
    off, on = tiny_cfg().train, tiny_cfg(spike_factor=10.0).train
    hist = [1.0, 2.0, 1.5, 1.2, 0.8]
    assert not T.is_spike(1e6, hist, off)
    assert T.is_spike(float("nan"), hist, off)  # never applied, guard or not
    assert T.is_spike(12.1, hist, on) and not T.is_spike(11.9, hist, on)  # median 1.2
    assert not T.is_spike(1e6, hist[:4], on)  # fewer than 5 norms: no judgement yet
    assert T.is_spike(float("inf"), [], on)
    for bad in ({"spike_factor": 1.0}, {"spike_factor": -2.0}, {"spike_window": 4}):
        with pytest.raises(C.ConfigError, match="spike_"):
            C.validate(tiny_cfg(**bad))


def test_spike_guard_skips_updates_and_resumes_with_its_history(data, tmp_path):
    """A factor just above 1 flags about every other norm once 5 are known: those updates are
    not applied (Adam's step count falls short by their number), a flagged norm still enters
    the history, and a resumed run continues the guard exactly."""
    cfg = tiny_cfg(spike_factor=1.0001, spike_window=6, stages=[{"length": 8, "epochs": 5}])
    T.train(cfg, tmp_path / "straight", data=data, progress=False, finalize=False)
    T.train(cfg, tmp_path / "split", data=data, progress=False, finalize=False, stop_after_epochs=3)
    T.train(cfg, tmp_path / "split", data=data, progress=False, finalize=False, resume=True)
    rows = [json.loads(ln) for ln in (tmp_path / "straight" / "metrics.jsonl").read_text().splitlines()]
    train = [r for r in rows if r["kind"] == "train"]
    flagged = [r["iteration"] for r in train if r["spike"]]
    assert len(train) == 10 and 1 <= len(flagged) <= 5 and min(flagged) >= 6
    ck = torch.load(tmp_path / "straight" / R.CHECKPOINT, weights_only=False)
    assert ck["position"]["spikes"] == len(flagged)
    assert ck["position"]["grad_norms"] == [r["grad_norm"] for r in train][-6:]
    assert max(int(s["step"]) for s in ck["optimizer"]["state"].values()) == 10 - len(flagged)
    b = torch.load(tmp_path / "split" / R.CHECKPOINT, weights_only=False)
    for k, v in ck["model"].items():
        assert torch.equal(v, b["model"][k]), k


def _diverging_at(monkeypatch, failing: set, seen: dict):
    """compute_gradients that reports a diverged simulation at the given 0-based iterations
    and records the parameters it was called with."""
    real = T.compute_gradients

    def fake(model, noise, batch, cfg, physics, iteration, dist):
        seen[iteration] = torch.cat([p.detach().reshape(-1).clone() for p in model.parameters()])
        if iteration in failing:
            for p in model.parameters():
                p.grad = torch.zeros_like(p)
            return {"diverged": "step 1, batch element 0: injected", "failed": 1.0}
        return real(model, noise, batch, cfg, physics, iteration, dist)

    monkeypatch.setattr(T, "compute_gradients", fake)


def test_a_divergence_streak_rewinds_to_the_last_healthy_state_and_resumes_exactly(
        data, tmp_path, monkeypatch):
    """Iterations 5-7 diverge (rewind_after = 3): at the third, the parameters go back to those
    of the validation after iteration 4 (undoing that iteration's update), the learning rate
    halves for the rest of the run, and a run resumed on either side of the rewind (the
    snapshot lives in the checkpoint) ends bit-identical."""
    cfg = tiny_cfg(rewind_after=3, batches_per_epoch=4, stages=[{"length": 8, "epochs": 3}])
    seen = {}
    _diverging_at(monkeypatch, {5, 6, 7}, seen)
    T.train(cfg, tmp_path / "straight", data=data, progress=False, finalize=False)
    assert not torch.equal(seen[5], seen[4])  # iteration 4 updated the model ...
    assert torch.equal(seen[8], seen[4])  # ... and the rewind undid it
    rows = [json.loads(ln) for ln in (tmp_path / "straight" / "metrics.jsonl").read_text().splitlines()]
    assert [(r["iteration"], r["to_iteration"], r["lr_scale"]) for r in rows
            if r["kind"] == "rewind"] == [(8, 4, 0.5)]
    lrs = {r["iteration"]: r["lr"] for r in rows if r["kind"] == "train"}
    assert lrs[8] == pytest.approx(3e-3) and lrs[9] == lrs[12] == pytest.approx(1.5e-3)
    ck = torch.load(tmp_path / "straight" / R.CHECKPOINT, weights_only=False)
    pos = ck["position"]
    assert (pos["rewinds"], pos["lr_scale"], pos["skipped"], pos["streak"]) == (1, 0.5, 3, 0)
    assert ck["healthy"]["iteration"] == 12
    for stop in (1, 2):  # before the rewind (needs the stored snapshot) and after it
        run = tmp_path / f"split{stop}"
        T.train(cfg, run, data=data, progress=False, finalize=False, stop_after_epochs=stop)
        T.train(cfg, run, data=data, progress=False, finalize=False, resume=True)
        b = torch.load(run / R.CHECKPOINT, weights_only=False)
        drop = lambda d: {k: v for k, v in d.items() if k != "seconds"}  # noqa: E731
        assert drop(b["position"]) == drop(pos)
        for k, v in ck["model"].items():
            assert torch.equal(v, b["model"][k]), (stop, k)
    C.validate(cfg)
    for bad in ({"rewind_after": -1}, {"rewind_lr_factor": 0.0}, {"rewind_lr_factor": 1.5}):
        with pytest.raises(C.ConfigError, match="rewind_"):
            C.validate(tiny_cfg(**bad))


def test_without_rewind_a_streak_only_skips(data, tmp_path, monkeypatch):
    cfg = tiny_cfg(rewind_after=0, batches_per_epoch=4, stages=[{"length": 8, "epochs": 3}])
    seen = {}
    _diverging_at(monkeypatch, {5, 6, 7}, seen)
    T.train(cfg, tmp_path / "run", data=data, progress=False, finalize=False)
    assert torch.equal(seen[8], seen[5]) and not torch.equal(seen[8], seen[4])
    pos = torch.load(tmp_path / "run" / R.CHECKPOINT, weights_only=False)["position"]
    assert (pos["rewinds"], pos["lr_scale"], pos["skipped"]) == (0, 1.0, 3)


def test_a_validation_where_every_window_diverged_scores_none(data):
    """No simulated window means no RMSE (None), not 0 cm: it must never become the best."""
    def diverging(batch, physics, sample=False):
        raise DivergenceError("step 1, batch element 0: injected")

    ds = R.windows(data[1], 8, tiny_cfg())
    val = T.validate(diverging, ds, tiny_cfg(), None, R.Dist())
    assert val == {"val_rmse_cm": None, "val_rmse_cm_sd": None, "val_windows": 0,
                   "val_failed": len(ds)} and len(ds) > 1


def test_one_diverged_window_costs_only_its_own_score(data):
    """evaluate_windows retries a diverged batch window by window: its batch-mates keep their
    scores (equal, to float32 rounding, to those of the batched evaluation)."""
    cfg = tiny_cfg()
    torch.manual_seed(0)
    model = GaitVAE(cfg.model).eval()
    ds = R.windows(data[1], 8, cfg)
    bad = int(ds[1]["index"])

    def diverging(batch, physics, sample=False):
        if bad in batch["index"].tolist():
            raise DivergenceError("step 2, batch element 1: injected")
        return model(batch, physics, sample=sample)

    ok = evaluate_windows(model, cfg, ds, None)
    ev = evaluate_windows(diverging, cfg, ds, None)
    assert ok["failed"] == 0 and ev["failed"] == 1 and len(ev["rmse_cm"]) == len(ds) - 1
    assert_close_f32(ev["rmse_cm"], ok["rmse_cm"][:1] + ok["rmse_cm"][2:], msg="batch-mates")
    assert ev["windows"] == ok["windows"][:1] + ok["windows"][2:]

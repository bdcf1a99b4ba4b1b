"""gaitdrake.vae.warmstart: the imitation loss is zero exactly on a model's own behaviour (so states,
torques and times are aligned), imitation recovers a teacher policy, and a run with a warm start
tracks, caches, imitates and then trains."""
import json

import numpy as np
import pytest
import torch

from gaitdrake.vae import config as C
from gaitdrake.vae import train as T
from gaitdrake.vae import warmstart as W
from gaitdrake.data.dataset import prepare, split_by_subject
from gaitdrake.errors import ConfigError
from gaitdrake.vae.model import GaitVAE

from test_model import TINY, make_trials


@pytest.fixture(scope="module")
def data(skeleton):
    return split_by_subject(prepare(make_trials(skeleton)), (0.5, 0.25, 0.25))


def _lively(model):
    """A model that does something: fresh output layers are scaled to near-zero torques."""
    with torch.no_grad():
        for net in (model.controller.policy, model.initializer.net):
            net[-1].weight.mul_(30.0)
    return model


def _behaviour(model, batch, eps):
    """What `model` itself does on `batch`: s₀ from its initializer, then its controller on some
    other state sequence; returns (states [B, T, 42], torques [B, T−1, 15])."""
    L = model.skeleton.layout
    g = torch.Generator().manual_seed(5)
    with torch.no_grad():
        mu, logvar = model.encode(batch["x"], batch["xdot"], batch["mask"])
        z = model.reparameterize(mu, logvar, eps)
        s0 = model.initializer(z)
        B, Tn = batch["x"].shape[:2]
        states = s0[:, None].repeat(1, Tn, 1) + 0.05 * torch.randn(B, Tn, L.nx, generator=g,
                                                                   dtype=torch.float64)
        states[:, 0] = s0
        u = torch.stack([model.controller(states[:, k], z, torch.full((B,), k * model.cfg.dt))
                         for k in range(Tn - 1)], 1)
    return states, u


def test_imitation_loss_vanishes_on_the_models_own_behaviour(data):
    cfg = C.from_dict({"model": {"kind": "physics", **TINY}})
    torch.manual_seed(0)
    model = _lively(GaitVAE(cfg.model))
    ds = T.windows(data[0], 6, cfg)
    batch = T.collate([ds[i] for i in range(3)])
    eps = torch.randn(3, cfg.model.z_dim, generator=torch.Generator().manual_seed(1))
    states, u = _behaviour(model, batch, eps)
    loss, terms = W.imitation_loss(model, batch, states, u, 0.0, eps)
    assert terms["ctrl_torque_rel2"] < 1e-14 and terms["init_q_rad2"] < 1e-14  # float32 nets
    assert terms["init_v"] < 1e-14
    # one step of time misalignment is visible
    shifted = torch.cat([u[:, 1:], u[:, -1:]], 1)
    assert W.imitation_loss(model, batch, states, shifted, 0.0, eps)[1]["ctrl_torque_rel2"] > 1e-6


def test_imitation_recovers_a_teacher_policy(data):
    cfg = C.from_dict({"seed": 2, "model": {"kind": "physics", **TINY},
                       "train": {"stages": [{"length": 6, "epochs": 1}]},
                       "warm_start": {"steps": 150, "batch_size": 8, "lr": 1e-2, "w_kl": 0.0,
                                      "noise_q": 0.0, "noise_v": 0.0,
                                      "length": 12, "sub_length": 12}})
    torch.manual_seed(1)
    teacher = _lively(GaitVAE(cfg.model))
    ds = T.windows(data[0], 12, cfg)
    items = [ds[i] for i in range(4)]
    batch = T.collate(items)
    eps = torch.zeros(4, cfg.model.z_dim)
    states, u = _behaviour(teacher, batch, eps)
    tracked = {"items": items, "states": states.numpy(), "torques": u.numpy()}
    torch.manual_seed(2)
    student = GaitVAE(cfg.model)
    before = W.imitation_loss(student, batch, states, u, 0.0, eps)[1]
    log = W.imitate(student, tracked, cfg, progress=False)
    after = W.imitation_loss(student, batch, states, u, 0.0, eps)[1]
    assert len(log) == 150
    assert after["ctrl_torque_rel2"] < 0.1 * before["ctrl_torque_rel2"]
    assert after["init_q_rad2"] < 0.1 * before["init_q_rad2"]


def test_perturbed_states_get_the_corrective_experts_torques(data):
    cfg = C.from_dict({"model": {"kind": "physics", **TINY}})
    model = GaitVAE(cfg.model)
    L = model.skeleton.layout
    g = torch.Generator().manual_seed(0)
    states = torch.randn(3, 7, L.nx, generator=g, dtype=torch.float64)
    tau = model.controller.tau
    torques = 0.5 * tau * torch.rand(3, 6, L.nu, generator=g, dtype=torch.float64)
    S, U = W._perturbed(model, states, torques, torch.Generator().manual_seed(1), 0.05, 0.5, 2000.0)
    assert torch.equal(S[:, 0], states[:, 0])  # the initializer's target stays exact
    untouched = np.setdiff1d(np.arange(L.nx), np.concatenate([L.joint_q, L.nq + L.joint_v]))
    assert torch.equal(S[..., untouched], states[..., untouched])
    dq = S[:, :-1, L.joint_q] - states[:, :-1, L.joint_q]
    assert dq.abs().max() > 1e-3
    k = 2000.0 * tau / tau.max()
    expected = torch.clamp(torques - k * dq, -tau, tau)
    torch.testing.assert_close(U, expected, rtol=0, atol=1e-9)
    assert (U.abs() <= tau + 1e-12).all()


def test_a_warm_started_run_tracks_caches_imitates_and_trains(data, tmp_path):
    d = {"seed": 3, "model": {"kind": "physics", **TINY},
         "train": {"batch_size": 2, "stages": [{"length": 4, "epochs": 1}], "eval_length": 6,
                   "workers": 0, "batches_per_epoch": 1, "val_windows": 2, "test_windows": 2},
         "data": {"stride": 6},
         "warm_start": {"windows": 2, "length": 8, "track_iterations": 1, "steps": 5,
                        "batch_size": 4, "workers": 1, "cache_dir": str(tmp_path / "cache")}}
    cfg = C.from_dict(d)
    T.train(cfg, tmp_path / "a", data=data, progress=False, finalize=False)
    recs = [json.loads(ln) for ln in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    ws = [r for r in recs if r["kind"] == "warm_start"]
    assert len(ws) == 1 and ws[0]["windows"] == 2 and not ws[0]["track_cached"]
    assert np.isfinite(ws[0]["track_rmse_cm_mean"]) and ws[0]["imitation_loss_last"] >= 0
    assert len(list((tmp_path / "cache").glob("tracked_*.npz"))) == 1
    # a second run reuses the tracked windows and, being deterministic, ends identically
    T.train(cfg, tmp_path / "b", data=data, progress=False, finalize=False)
    recs_b = [json.loads(ln) for ln in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert [r for r in recs_b if r["kind"] == "warm_start"][0]["track_cached"]
    a = torch.load(tmp_path / "a" / T.CHECKPOINT, weights_only=False)["model"]
    b = torch.load(tmp_path / "b" / T.CHECKPOINT, weights_only=False)["model"]
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_warm_start_config_is_checked():
    with pytest.raises(ConfigError, match="physics"):
        C.from_dict({"model": {"kind": "kinematic"}, "warm_start": {"windows": 2}})
    with pytest.raises(ConfigError, match="sub_length"):
        C.from_dict({"warm_start": {"length": 10, "sub_length": 20}})
    with pytest.raises(ConfigError, match="unknown key"):
        C.from_dict({"warm_start": {"window": 2}})

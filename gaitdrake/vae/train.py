"""Training: curriculum over window length, Adam, gradient clipping, validation every epoch,
atomic checkpoints with exact resume, JSON-lines metrics, data parallel under torchrun (gloo).

    train(cfg, out_dir, resume=False) -> dict of final metrics

Run folder: config.toml, checkpoint.pt, metrics.jsonl (one line per iteration and per
validation), then what gaitdrake.vae.evaluate.finalize writes (metrics.json, plots, reconstructions).

An iteration: gradients of the batch (averaged over ranks), clipped; then the update, unless
the simulation diverged (counted; after `rewind_after` in a row, the rewind), or the spike
guard flags the gradient. An epoch ends with a validation, the curriculum's next position, the
wall-clock budget, the checkpoint and, every `record_every` epochs, a recording.

Determinism: the window order of every epoch is a permutation seeded by (seed, epoch) and the
reparameterisation noise of a window by (seed, iteration, window index), so a run is a function
of its config, and neither resuming nor the number of data-parallel ranks changes it (up to
float summation order in the gradient all-reduce).
"""
from __future__ import annotations

import copy
import json
import math
import os
import random
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
import torch.distributed as tdist
from torch.utils.data import Subset
from tqdm import tqdm

from gaitdrake.errors import ConfigError, DivergenceError
from gaitdrake.io.records import read_metrics
from gaitdrake.vae import config as config_mod
from gaitdrake.vae.evaluate import evaluate_windows, finalize as finalize_run, record_epoch
from gaitdrake.vae.loss import LearnedNoise, elbo_loss
from gaitdrake.vae.model import GaitVAE
from gaitdrake.vae.run import (CHECKPOINT, Dist, collate, init_distributed, load_data,
                               make_physics, read_checkpoint, windows)


@dataclass
class Position:
    """Where training is: curriculum stage, epoch within it, epochs and iterations so far.
    skipped: updates dropped because the simulation diverged; spikes: updates dropped by the
    gradient-spike guard or for a non-finite gradient; grad_norms: the guard's history (the
    recent norms before clipping). streak: consecutive diverged iterations; rewinds, lr_scale:
    how often training went back to the last healthy state (TrainConfig.rewind_after) and the
    learning-rate factor that left it with."""

    stage: int = 0
    epoch: int = 0
    global_epoch: int = 0
    iteration: int = 0
    seconds: float = 0.0
    skipped: int = 0
    spikes: int = 0
    grad_norms: list = field(default_factory=list)
    streak: int = 0
    rewinds: int = 0
    lr_scale: float = 1.0
    done: bool = False
    best_val_rmse_cm: float = float("inf")


def window_noise(seed: int, iteration: int, index, z_dim: int) -> torch.Tensor:
    """ε [B, z_dim] for windows `index` [B] at `iteration`: a function of (seed, iteration, index)
    only, so that sharding a batch over ranks does not change the draws."""
    out = []
    for i in torch.as_tensor(index).tolist():
        g = torch.Generator().manual_seed((seed * 1_000_003 + iteration) * 1_000_033 + int(i))
        out.append(torch.randn(z_dim, generator=g))
    return torch.stack(out)


def learning_rate(train_cfg, iteration: int, total: int) -> float:
    """The learning rate of `iteration` (0-based) of `total` planned (TrainConfig.lr_schedule)."""
    if train_cfg.lr_schedule == "constant" or total <= 1:
        return train_cfg.lr
    f = train_cfg.lr_final
    progress = min(iteration, total - 1) / (total - 1)
    return train_cfg.lr * (f + (1.0 - f) * 0.5 * (1.0 + math.cos(math.pi * progress)))


def is_spike(norm: float, history: list, train_cfg) -> bool:
    """The gradient-spike guard (TrainConfig.spike_factor): is this norm (before clipping) more
    than spike_factor × the median of the recent ones? Clipping bounds a spike's size but not
    its direction, and Adam's moments carry that direction on for ~10 iterations. A non-finite
    norm counts as a spike whether the guard is on or not: applied, it would make every
    parameter NaN."""
    if not math.isfinite(norm):
        return True
    if not train_cfg.spike_factor:
        return False
    return len(history) >= 5 and norm > train_cfg.spike_factor * float(np.median(history))


def compute_gradients(model, noise, batch, cfg, physics, iteration: int, dist: Dist) -> dict:
    """Forward + backward on this rank's shard, gradients averaged over ranks (left in .grad).

    Returns the loss terms (averaged over ranks) with "failed" = 1.0 if any rank's simulation
    diverged, in which case every rank's gradients are zero.
    """
    params = [p for p in list(model.parameters()) + list(noise.parameters()) if p.requires_grad]
    for p in params:
        p.grad = None
    eps = window_noise(cfg.seed, iteration, batch["index"], cfg.model.z_dim)
    failed = 0.0
    try:
        dec, mu, logvar = model(batch, physics, sample=True, eps=eps)
        loss, terms = elbo_loss(batch, dec, mu, logvar, cfg.loss, model.skeleton, iteration,
                                noise if cfg.loss.learn_sigma else None)
        loss.backward()
    except DivergenceError as e:
        failed, terms = 1.0, {"diverged": str(e)[:200]}
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    if dist.world > 1:
        failed = _all_reduce(params, terms, failed, dist)
    if failed:
        for p in params:
            p.grad.zero_()
    terms["failed"] = failed
    return terms


def _all_reduce(params: list, terms: dict, failed: float, dist: Dist) -> float:
    """Average the gradients (in float64) and the float loss terms over the ranks; returns
    1.0 if any rank's simulation diverged."""
    flag = torch.tensor([failed])
    tdist.all_reduce(flag)
    failed = float(flag.item() > 0)
    flat = torch.cat([p.grad.reshape(-1).to(torch.float64) for p in params])
    tdist.all_reduce(flat)
    flat /= dist.world
    k = 0
    for p in params:
        n = p.numel()
        p.grad.copy_(flat[k:k + n].view_as(p).to(p.dtype))
        k += n
    if not failed:
        keys = sorted(k for k, v in terms.items() if isinstance(v, float))
        vals = torch.tensor([terms[k] for k in keys], dtype=torch.float64)
        tdist.all_reduce(vals)
        terms.update({k: float(v) / dist.world for k, v in zip(keys, vals)})
    return failed


@torch.no_grad()
def validate(model, dataset, cfg, physics, dist: Dist) -> dict:
    """Posterior-mean reconstruction RMSE (cm) on `dataset`, gradient-free physics, sharded over
    ranks. Returns val_rmse_cm (mean over windows), val_rmse_cm_sd, val_windows, val_failed;
    the RMSEs are None when no window simulated (an error of 0 would read as a perfect model)."""
    ev = evaluate_windows(model, cfg, Subset(dataset, range(dist.rank, len(dataset), dist.world)),
                          physics)
    vals, failed = ev["rmse_cm"], ev["failed"]
    s = torch.tensor([sum(vals), sum(v * v for v in vals), len(vals), failed], dtype=torch.float64)
    if dist.world > 1:
        tdist.all_reduce(s)
    n = float(s[2])
    mean = float(s[0]) / n if n else None
    sd = max(float(s[1]) / n - mean ** 2, 0.0) ** 0.5 if n else None
    return {"val_rmse_cm": mean, "val_rmse_cm_sd": sd, "val_windows": int(s[2]),
            "val_failed": int(s[3])}


# ------------------------------------------------------------------------- checkpoints

def _atomic_save(obj, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def snapshot(model, noise, optimizer, pos: Position) -> dict:
    """Copies of the state a rewind restores (TrainConfig.rewind_after)."""
    return copy.deepcopy({"model": model.state_dict(), "noise": noise.state_dict(),
                          "optimizer": optimizer.state_dict(), "iteration": pos.iteration})


def save_checkpoint(path: Path, cfg, model, noise, optimizer, pos: Position,
                    healthy: dict | None = None) -> None:
    """Atomically write model, optimizer, RNG states, curriculum position and config, and the
    last healthy snapshot (in the same file, so a resumed run rewinds exactly as it would have)."""
    _atomic_save({
        "config": config_mod.to_dict(cfg),
        "model": model.state_dict(),
        "noise": noise.state_dict(),
        "optimizer": optimizer.state_dict(),
        "position": pos.__dict__,
        "healthy": healthy,
        "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(),
                "python": random.getstate()},
    }, path)


def init_weights_from(model, cfg) -> Path:
    """Load the model weights of the run cfg.train.init_from (a folder or a checkpoint file)
    into `model`; its model config must equal cfg.model. Returns the checkpoint's path."""
    src = Path(cfg.train.init_from)
    path = src / CHECKPOINT if src.is_dir() else src
    if not path.is_file():
        raise ConfigError(f"train.init_from = {cfg.train.init_from!r}: no checkpoint at {path}")
    ck, theirs = read_checkpoint(path)
    if theirs.model != cfg.model:
        diff = [f.name for f in fields(theirs.model)
                if getattr(theirs.model, f.name) != getattr(cfg.model, f.name)]
        raise ConfigError(f"train.init_from: the model config of {path} differs in {diff}; "
                          "fine-tuning needs the same model")
    model.load_state_dict(ck["model"])
    return path


def _restore(ck: dict, model, noise, optimizer) -> tuple[Position, dict | None]:
    """Model, noise, optimizer and RNG states from a checkpoint; (position, healthy snapshot)."""
    model.load_state_dict(ck["model"])
    noise.load_state_dict(ck["noise"])
    optimizer.load_state_dict(ck["optimizer"])
    torch.set_rng_state(ck["rng"]["torch"])
    np.random.set_state(ck["rng"]["numpy"])
    random.setstate(ck["rng"]["python"])
    return Position(**ck["position"]), ck.get("healthy")


# ------------------------------------------------------------------------------ the run

@dataclass
class _Run:
    """A run in progress: its config and folder, model, optimizer, physics, data, position."""

    cfg: object
    out: Path
    dist: Dist
    model: GaitVAE
    noise: LearnedNoise
    params: list
    optimizer: torch.optim.Optimizer
    pos: Position
    healthy: dict | None
    test_set: list
    val_ds: object
    train_windows: dict
    total: int
    bar: tqdm
    physics: object = None
    own_physics: bool = False
    t0: float = 0.0

    @property
    def metrics_path(self) -> Path:
        return self.out / "metrics.jsonl"

    def close(self) -> None:
        self.bar.close()
        if self.own_physics and self.physics is not None:
            self.physics.close()


def train(cfg, out_dir: str | Path, *, resume: bool = False, data=None, physics=None,
          stop_after_epochs: int | None = None, progress: bool = True, finalize: bool = True) -> dict:
    """Train the model of `cfg` (a gaitdrake.vae.config.RunConfig) into out_dir. With resume=True the
    run continues from out_dir/checkpoint.pt under the config stored there (cfg may be None).

    data: optional (train, val, test) lists of Prepared (default: load_data(cfg)); physics: an
    open gaitdrake.physics.bridge.Physics to reuse (default: one is made and closed here).
    stop_after_epochs: return after that many epochs in this call (the run stays resumable).
    finalize: write the final evaluation (metrics.json, plots, reconstructions) when done.
    Returns the last validation metrics (plus the final test metrics when finalized).
    """
    run = _open(cfg, Path(out_dir), resume, data, physics, progress)
    result, epochs_run = {}, 0
    try:
        while not run.pos.done:
            stage = run.cfg.train.stages[run.pos.stage]
            _train_epoch(run, stage)
            result = _end_epoch(run, stage)
            epochs_run += 1
            if stop_after_epochs is not None and epochs_run >= stop_after_epochs and not run.pos.done:
                return result
        run.bar.close()
        if finalize and run.dist.main:
            result = {**result, **finalize_run(run.out, run.model, run.cfg, run.test_set,
                                               run.physics, run.pos)}
        return result
    finally:
        run.close()


def _start(cfg, out: Path, resume: bool, dist: Dist) -> tuple[object, dict | None]:
    """Check the run folder; (the run's config, the checkpoint to resume or None)."""
    ck_path = out / CHECKPOINT
    if dist.main:
        out.mkdir(parents=True, exist_ok=True)
        if not resume and ck_path.exists():
            raise FileExistsError(f"{ck_path} exists: pass --resume to continue, or a new --out")
    if not resume:
        if cfg is None:
            raise ValueError("a config is needed to start a run (only a resumed run has one)")
        return cfg, None
    if not ck_path.exists():
        raise FileNotFoundError(f"{ck_path}: nothing to resume")
    ck, stored = read_checkpoint(ck_path)
    if cfg is not None and cfg != stored:
        # the checkpoint's config is the run's; silently preferring either would mislead
        raise ConfigError(f"the config given differs from the one in {ck_path}: resume "
                          "with the same config (or none), or start a new run folder")
    return stored, ck


def _open(cfg, out: Path, resume: bool, data, physics, progress: bool) -> _Run:
    """Everything a run needs, fresh or restored from its checkpoint."""
    dist = init_distributed()
    cfg, ck = _start(cfg, out, resume, dist)
    _seed_everything(cfg.seed)
    train_set, val_set, test_set = data if data is not None else load_data(cfg)
    if not train_set or not val_set:
        raise ValueError(f"need training and validation subjects; got {len(train_set)} train and "
                         f"{len(val_set)} validation trials")
    model = GaitVAE(cfg.model)
    noise = LearnedNoise(cfg.loss.sigma_x, cfg.loss.sigma_xdot)
    params = list(model.parameters()) + (list(noise.parameters()) if cfg.loss.learn_sigma else [])
    optimizer = torch.optim.Adam(params, lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
    pos, healthy = Position(), None
    init_path = init_weights_from(model, cfg) if ck is None and cfg.train.init_from else None
    if ck is not None:
        pos, healthy = _restore(ck, model, noise, optimizer)
    if dist.main:
        (out / "config.toml").write_text(config_mod.dumps(cfg))
        truncate_metrics(out / "metrics.jsonl", pos.iteration)
    stages = cfg.train.stages
    val_ds = windows(val_set, cfg.train.eval_length, cfg, cfg.train.val_windows, cfg.seed)
    train_windows = {s.length: windows(train_set, s.length, cfg) for s in stages}  # built once
    total = sum(_n_batches(len(train_windows[s.length]), cfg) * s.epochs for s in stages)
    bar = tqdm(total=total, initial=min(pos.iteration, total), unit="it",
               disable=not (progress and dist.main), desc="train")
    if init_path is not None and dist.main:
        bar.write(f"model weights from {init_path}")
    run = _Run(cfg, out, dist, model, noise, params, optimizer, pos, healthy, test_set, val_ds,
               train_windows, total, bar, t0=time.perf_counter() - pos.seconds)
    run.physics, run.own_physics = (physics, False) if physics is not None else (
        make_physics(cfg, dist), True)
    return run


def _train_epoch(run: _Run, stage) -> None:
    ds = run.train_windows[stage.length]
    if len(ds) == 0:
        raise ValueError(f"no training window of {stage.length} frames in the data")
    run.model.train()
    for local in _epoch_batches(len(ds), run.cfg, run.pos.global_epoch, run.dist):
        rec, rewind = _iteration(run, collate([ds[i] for i in local]), stage)
        _log_iteration(run, rec, rewind, stage)


def _iteration(run: _Run, batch: dict, stage) -> tuple[dict, dict | None]:
    """One iteration; returns its metrics record and the rewind record (None if none)."""
    cfg, pos = run.cfg, run.pos
    terms = compute_gradients(run.model, run.noise, batch, cfg, run.physics, pos.iteration, run.dist)
    gnorm = float(torch.nn.utils.clip_grad_norm_(run.params, cfg.train.grad_clip))
    lr = learning_rate(cfg.train, pos.iteration, run.total) * pos.lr_scale
    for group in run.optimizer.param_groups:
        group["lr"] = lr
    spike, rewind = False, None
    if terms["failed"]:
        rewind = _after_divergence(run)
    else:
        spike = _guarded_step(run, gnorm)
    pos.iteration += 1
    pos.seconds = time.perf_counter() - run.t0
    rec = {"kind": "train", "iteration": pos.iteration, "epoch": pos.global_epoch,
           "stage": pos.stage, "length": stage.length, "grad_norm": gnorm,
           "lr": lr, "seconds": round(pos.seconds, 3), "spike": spike, **terms}
    return rec, rewind


def _guarded_step(run: _Run, gnorm: float) -> bool:
    """The update, unless the spike guard flags the gradient norm; True if it was skipped."""
    pos, train_cfg = run.pos, run.cfg.train
    pos.streak = 0
    spike = is_spike(gnorm, pos.grad_norms, train_cfg)
    if spike:
        pos.spikes += 1
    else:
        run.optimizer.step()
    if math.isfinite(gnorm):
        pos.grad_norms = (pos.grad_norms + [gnorm])[-train_cfg.spike_window:]
    return spike


def _after_divergence(run: _Run) -> dict | None:
    """Count a diverged iteration (no update); rewind after `rewind_after` in a row."""
    pos, train_cfg = run.pos, run.cfg.train
    pos.skipped += 1
    pos.streak += 1
    if train_cfg.rewind_after and pos.streak >= train_cfg.rewind_after and run.healthy:
        return _rewind(run.model, run.noise, run.optimizer, pos, run.healthy, train_cfg)
    return None


def _rewind(model, noise, optimizer, pos: Position, healthy: dict, train_cfg) -> dict:
    """Restore the healthy snapshot's model, noise and optimizer (every rank holds the same
    one: validation is all-reduced) and lower the learning rate for the rest of the run. The
    iteration count, curriculum and data order go on: only the parameters go back."""
    model.load_state_dict(healthy["model"])
    noise.load_state_dict(healthy["noise"])
    optimizer.load_state_dict(copy.deepcopy(healthy["optimizer"]))
    pos.lr_scale *= train_cfg.rewind_lr_factor
    pos.rewinds += 1
    pos.streak = 0
    return {"kind": "rewind", "iteration": pos.iteration + 1, "to_iteration": healthy["iteration"],
            "lr_scale": pos.lr_scale}


def _log_iteration(run: _Run, rec: dict, rewind: dict | None, stage) -> None:
    if run.dist.main:
        _append(run.metrics_path, rec)
        if rewind is not None:
            _append(run.metrics_path, rewind)
            run.bar.write(f"iteration {run.pos.iteration}: {run.cfg.train.rewind_after} diverged "
                          f"iterations in a row; back to the state of iteration "
                          f"{rewind['to_iteration']}, learning rate x{run.pos.lr_scale:g}")
    run.bar.update(1)
    run.bar.set_postfix(T=stage.length, loss=f"{rec.get('loss', float('nan')):.3g}",
                        rmse=f"{rec.get('rmse_cm', float('nan')):.2f}cm")


def _end_epoch(run: _Run, stage) -> dict:
    """Validate, keep a healthy snapshot, advance the curriculum, check the budget, save the
    checkpoint and the recording. Returns the validation record."""
    cfg, pos = run.cfg, run.pos
    run.model.eval()
    val = validate(run.model, run.val_ds, cfg, run.physics, run.dist)
    pos.seconds = time.perf_counter() - run.t0
    val.update(kind="val", iteration=pos.iteration, epoch=pos.global_epoch,
               stage=pos.stage, length=stage.length, seconds=round(pos.seconds, 3))
    if val["val_windows"]:
        pos.best_val_rmse_cm = min(pos.best_val_rmse_cm, val["val_rmse_cm"])
    if cfg.train.rewind_after and val["val_windows"] and not val["val_failed"]:
        run.healthy = snapshot(run.model, run.noise, run.optimizer, pos)  # only a rewind reads it
    if run.dist.main:
        failed = f" ({val['val_failed']} windows diverged)" if val["val_failed"] else ""
        score = (f"{val['val_rmse_cm']:.2f} ± {val['val_rmse_cm_sd']:.2f} cm"
                 if val["val_windows"] else "none (every window diverged)")
        run.bar.write(f"epoch {pos.global_epoch} (T={stage.length}): val RMSE {score}{failed}")
    _advance(pos, stage, cfg.train)
    if run.dist.main:
        _append(run.metrics_path, val)
        save_checkpoint(run.out / CHECKPOINT, cfg, run.model, run.noise, run.optimizer, pos,
                        run.healthy)
        every = cfg.train.record_every
        if every and pos.global_epoch % every == 0:
            record_epoch(run.out, run.model, cfg, run.val_ds, run.physics, pos.global_epoch)
    return val


def _advance(pos: Position, stage, train_cfg) -> None:
    """The next epoch of the curriculum; done after the last stage or past the budget."""
    pos.epoch += 1
    pos.global_epoch += 1
    if pos.epoch >= stage.epochs:
        pos.stage, pos.epoch = pos.stage + 1, 0
    over_budget = train_cfg.budget_seconds and pos.seconds > train_cfg.budget_seconds
    pos.done = pos.stage >= len(train_cfg.stages) or bool(over_budget)


# ---------------------------------------------------------------------- data order, logs

def _seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def _epoch_batches(n: int, cfg, global_epoch: int, dist: Dist) -> list[list[int]]:
    """This rank's share of each global batch of the epoch (global batch = cfg.train.batch_size,
    split evenly; the last partial batch is dropped, a small set is cycled to fill one)."""
    B = cfg.train.batch_size
    if B % dist.world:
        raise ValueError(f"train.batch_size {B} is not divisible by the {dist.world} ranks")
    g = torch.Generator().manual_seed(cfg.seed * 7919 + global_epoch)
    perm = torch.randperm(n, generator=g).tolist()
    n_batches = _n_batches(n, cfg)
    order = (perm * (B // n + 1))[: n_batches * B] if n < B else perm[: n_batches * B]
    return [order[k * B:(k + 1) * B][dist.rank::dist.world] for k in range(n_batches)]


def _n_batches(n: int, cfg) -> int:
    b = max(1, n // cfg.train.batch_size)
    return min(b, cfg.train.batches_per_epoch) if cfg.train.batches_per_epoch else b


def _append(path: Path, rec: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(rec) + "\n")


def truncate_metrics(path: Path, iteration: int) -> None:
    """Keep the records up to `iteration` (those the checkpoint covers); drop the rest."""
    if not path.exists():
        return
    rows = read_metrics(path)[0] if iteration else []  # a torn line is dropped here too
    path.write_text("".join(json.dumps(r) + "\n" for r in rows if r["iteration"] <= iteration))

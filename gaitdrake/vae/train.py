"""Training: curriculum over window length, Adam, gradient clipping, validation every epoch,
atomic checkpoints with exact resume, JSON-lines metrics, data parallel under torchrun (gloo).

    train(cfg, out_dir, resume=False) -> dict of final metrics

Run folder: config.toml, checkpoint.pt, metrics.jsonl (one line per iteration and per
validation), then what gaitdrake.vae.evaluate.finalize writes (metrics.json, plots, reconstructions).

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

from gaitdrake.vae import config as config_mod
from gaitdrake.errors import ConfigError, DivergenceError
from gaitdrake.vae.loss import LearnedNoise, elbo_loss
from gaitdrake.io.records import read_metrics

CHECKPOINT = "checkpoint.pt"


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


@dataclass
class Dist:
    """torch.distributed rank and world size (1 process: rank 0, world 1, no process group)."""

    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed() -> Dist:
    """Join the gloo process group when launched by torchrun (WORLD_SIZE > 1 in the env)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group("gloo")
    return Dist(dist.get_rank(), dist.get_world_size())


def load_data(cfg) -> tuple[list, list, list]:
    """The run's data: (train, val, test) lists of gaitdrake.data.dataset.Prepared, split by subject."""
    from gaitdrake.data.dataset import prepare, split_by_subject

    if cfg.data.source == "synth":
        from gaitdrake.data.synth import default_corpus

        trials = default_corpus(cfg.data.cache_dir or None)
    else:
        from gaitdrake.io.mocap import read_trials

        trials = [t for p in cfg.data.paths for t in read_trials(p)]
    prepared = prepare(trials, dt=cfg.model.dt)
    return split_by_subject(prepared, cfg.data.split, cfg.data.split_seed)


def windows(prepared: list, length: int, cfg, cap: int = 0, seed: int = 0):
    """WindowDataset of `length` frames (stride from cfg.data), optionally capped to `cap`
    windows chosen by a seeded shuffle (kept in their original order)."""
    from torch.utils.data import Subset

    from gaitdrake.data.dataset import WindowDataset

    ds = WindowDataset(prepared, length, cfg.data.stride or length)
    if cap and len(ds) > cap:
        keep = np.sort(np.random.default_rng(seed).permutation(len(ds))[:cap])
        ds = Subset(ds, keep.tolist())
    return ds


def collate(items: list[dict]) -> dict:
    from torch.utils.data import default_collate

    return default_collate(items)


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


def make_physics(cfg, dist: Dist):
    """The bridge for the physics model (None for the kinematic baseline). Under torchrun each
    rank steps in-process: the ranks are the parallelism."""
    if cfg.model.kind != "physics":
        return None
    from gaitdrake.physics.bridge import Physics
    from gaitdrake.body.skeleton import Subject

    workers = 0 if dist.world > 1 else cfg.train.workers
    return Physics(Subject(cfg.model.height_m, cfg.model.mass_kg), cfg.model.dt, workers=workers)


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
        import torch.distributed as tdist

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
    if failed:
        for p in params:
            p.grad.zero_()
    terms["failed"] = failed
    return terms


@torch.no_grad()
def validate(model, dataset, cfg, physics, dist: Dist) -> dict:
    """Posterior-mean reconstruction RMSE (cm) on `dataset`, gradient-free physics, sharded over
    ranks. Returns val_rmse_cm (mean over windows), val_rmse_cm_sd, val_windows, val_failed;
    the RMSEs are None when no window simulated (an error of 0 would read as a perfect model)."""
    from torch.utils.data import Subset

    from gaitdrake.vae.evaluate import evaluate_windows

    ev = evaluate_windows(model, cfg, Subset(dataset, range(dist.rank, len(dataset), dist.world)),
                          physics)
    vals, failed = ev["rmse_cm"], ev["failed"]
    s = torch.tensor([sum(vals), sum(v * v for v in vals), len(vals), failed], dtype=torch.float64)
    if dist.world > 1:
        import torch.distributed as tdist

        tdist.all_reduce(s)
    n = float(s[2])
    mean = float(s[0]) / n if n else None
    sd = max(float(s[1]) / n - mean ** 2, 0.0) ** 0.5 if n else None
    return {"val_rmse_cm": mean, "val_rmse_cm_sd": sd, "val_windows": int(s[2]),
            "val_failed": int(s[3])}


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


def read_checkpoint(path: Path) -> tuple[dict, "config_mod.RunConfig"]:
    """(checkpoint dict, its RunConfig) from a checkpoint file; DataError if unreadable."""
    from gaitdrake.errors import DataError

    try:
        ck = torch.load(path, map_location="cpu", weights_only=False)
        return ck, config_mod.from_dict(ck["config"])
    except Exception as e:
        raise DataError(f"{path}: unreadable checkpoint ({e})") from None


def load_model(run_dir: str | Path):
    """(model in eval mode, RunConfig, checkpoint dict) from RUN_DIR/checkpoint.pt."""
    from gaitdrake.vae.model import GaitVAE

    path = Path(run_dir) / CHECKPOINT
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no checkpoint (is {run_dir} a training run folder?)")
    ck, cfg = read_checkpoint(path)
    model = GaitVAE(cfg.model)
    model.load_state_dict(ck["model"])
    model.eval()
    return model, cfg, ck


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
    n_batches = max(1, n // B)
    if cfg.train.batches_per_epoch:
        n_batches = min(n_batches, cfg.train.batches_per_epoch)
    order = (perm * (B // n + 1))[: n_batches * B] if n < B else perm[: n_batches * B]
    return [order[k * B:(k + 1) * B][dist.rank::dist.world] for k in range(n_batches)]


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
    from tqdm import tqdm

    from gaitdrake.vae.model import GaitVAE

    out = Path(out_dir)
    dist = init_distributed()
    ck_path = out / CHECKPOINT
    if dist.main:
        out.mkdir(parents=True, exist_ok=True)
        if not resume and ck_path.exists():
            raise FileExistsError(f"{ck_path} exists: pass --resume to continue, or a new --out")
    if resume and not ck_path.exists():
        raise FileNotFoundError(f"{ck_path}: nothing to resume")
    if resume:
        ck, stored = read_checkpoint(ck_path)
        if cfg is not None and cfg != stored:
            # the checkpoint's config is the run's; silently preferring either would mislead
            raise ConfigError(f"the config given differs from the one in {ck_path}: resume "
                              "with the same config (or none), or start a new run folder")
        cfg = stored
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
    init_path = init_weights_from(model, cfg) if not resume and cfg.train.init_from else None
    if resume:
        model.load_state_dict(ck["model"])
        noise.load_state_dict(ck["noise"])
        optimizer.load_state_dict(ck["optimizer"])
        # fields only: checkpoints before this version also stored a validation history
        known = {f.name for f in fields(Position)}
        pos = Position(**{k: v for k, v in ck["position"].items() if k in known})
        healthy = ck.get("healthy")
        torch.set_rng_state(ck["rng"]["torch"])
        np.random.set_state(ck["rng"]["numpy"])
        random.setstate(ck["rng"]["python"])
    metrics_path = out / "metrics.jsonl"
    if dist.main:
        (out / "config.toml").write_text(config_mod.dumps(cfg))
        _truncate_metrics(metrics_path, pos.iteration if resume else 0)
    own_physics = physics is None
    physics = physics if physics is not None else make_physics(cfg, dist)
    stages = cfg.train.stages
    val_ds = windows(val_set, cfg.train.eval_length, cfg, cfg.train.val_windows, cfg.seed)
    train_windows = {s.length: windows(train_set, s.length, cfg) for s in stages}  # built once
    total = sum(_n_batches(len(train_windows[s.length]), cfg) * s.epochs for s in stages)
    bar = tqdm(total=total, initial=min(pos.iteration, total), unit="it", disable=not (progress and dist.main),
               desc="train")
    if init_path is not None and dist.main:
        bar.write(f"model weights from {init_path}")
    result, epochs_run, t0 = {}, 0, time.perf_counter() - pos.seconds
    try:
        if not resume and cfg.warm_start.windows:
            # counted in the run's seconds: its cost is part of the training time it may save
            rec = _warm_start(model, cfg, train_set, out, dist, progress)
            model.eval()  # what imitation alone achieves, before any step through the simulator
            after = validate(model, val_ds, cfg, physics, dist)
            rec.update(iteration=0, val_rmse_cm_after_imitation=after["val_rmse_cm"],
                       val_rmse_cm_sd_after_imitation=after["val_rmse_cm_sd"],
                       seconds=round(time.perf_counter() - t0, 1))
            if dist.main:
                _append(metrics_path, rec)
                bar.write(f"warm start: {rec['windows']} windows tracked to "
                          f"{rec['track_rmse_cm_mean']:.2f} cm in {rec['track_seconds']:.0f} s, "
                          f"imitation loss {rec['imitation_loss_first']:.3g} -> "
                          f"{rec['imitation_loss_last']:.3g} in {rec['imitation_seconds']:.0f} s; "
                          f"val RMSE {after['val_rmse_cm'] or float('nan'):.2f} cm")
        while not pos.done:
            stage = stages[pos.stage]
            ds = train_windows[stage.length]
            if len(ds) == 0:
                raise ValueError(f"no training window of {stage.length} frames in the data")
            model.train()
            for local in _epoch_batches(len(ds), cfg, pos.global_epoch, dist):
                batch = collate([ds[i] for i in local])
                terms = compute_gradients(model, noise, batch, cfg, physics, pos.iteration, dist)
                gnorm = torch.nn.utils.clip_grad_norm_(params, cfg.train.grad_clip)
                lr = learning_rate(cfg.train, pos.iteration, total) * pos.lr_scale
                for group in optimizer.param_groups:
                    group["lr"] = lr
                gnorm, spike = float(gnorm), False
                rewind = None
                if terms["failed"]:
                    pos.skipped += 1
                    pos.streak += 1
                    if cfg.train.rewind_after and pos.streak >= cfg.train.rewind_after and healthy:
                        rewind = _rewind(model, noise, optimizer, pos, healthy, cfg.train)
                else:
                    pos.streak = 0
                    spike = is_spike(gnorm, pos.grad_norms, cfg.train)
                    if spike:
                        pos.spikes += 1
                    else:
                        optimizer.step()
                    if math.isfinite(gnorm):
                        pos.grad_norms = (pos.grad_norms + [gnorm])[-cfg.train.spike_window:]
                pos.iteration += 1
                pos.seconds = time.perf_counter() - t0
                rec = {"kind": "train", "iteration": pos.iteration, "epoch": pos.global_epoch,
                       "stage": pos.stage, "length": stage.length, "grad_norm": gnorm,
                       "lr": lr, "seconds": round(pos.seconds, 3), "spike": spike, **terms}
                if dist.main:
                    _append(metrics_path, rec)
                    if rewind is not None:
                        _append(metrics_path, rewind)
                        bar.write(f"iteration {pos.iteration}: {cfg.train.rewind_after} diverged "
                                  f"iterations in a row; back to the state of iteration "
                                  f"{rewind['to_iteration']}, learning rate x{pos.lr_scale:g}")
                bar.update(1)
                bar.set_postfix(T=stage.length, loss=f"{terms.get('loss', float('nan')):.3g}",
                                rmse=f"{terms.get('rmse_cm', float('nan')):.2f}cm")
            model.eval()
            val = validate(model, val_ds, cfg, physics, dist)
            pos.seconds = time.perf_counter() - t0
            val.update(kind="val", iteration=pos.iteration, epoch=pos.global_epoch,
                       stage=pos.stage, length=stage.length, seconds=round(pos.seconds, 3))
            if val["val_windows"]:
                pos.best_val_rmse_cm = min(pos.best_val_rmse_cm, val["val_rmse_cm"])
            if cfg.train.rewind_after and val["val_windows"] and not val["val_failed"]:
                healthy = snapshot(model, noise, optimizer, pos)  # only a rewind reads it
            if dist.main:
                failed = f" ({val['val_failed']} windows diverged)" if val["val_failed"] else ""
                score = (f"{val['val_rmse_cm']:.2f} ± {val['val_rmse_cm_sd']:.2f} cm"
                         if val["val_windows"] else "none (every window diverged)")
                bar.write(f"epoch {pos.global_epoch} (T={stage.length}): val RMSE {score}{failed}")
            pos.epoch += 1
            pos.global_epoch += 1
            if pos.epoch >= stage.epochs:
                pos.stage, pos.epoch = pos.stage + 1, 0
            over_budget = cfg.train.budget_seconds and pos.seconds > cfg.train.budget_seconds
            pos.done = pos.stage >= len(stages) or bool(over_budget)
            if dist.main:
                _append(metrics_path, val)
                save_checkpoint(ck_path, cfg, model, noise, optimizer, pos, healthy)
                every = cfg.train.record_every
                if every and pos.global_epoch % every == 0:
                    from gaitdrake.vae.evaluate import record_epoch

                    record_epoch(out, model, cfg, val_ds, physics, pos.global_epoch)
            result = val
            epochs_run += 1
            if stop_after_epochs is not None and epochs_run >= stop_after_epochs and not pos.done:
                return result
        bar.close()
        if finalize and dist.main:
            from gaitdrake.vae.evaluate import finalize as _finalize

            result = {**result, **_finalize(out, model, cfg, test_set, physics, pos)}
        return result
    finally:
        bar.close()
        if own_physics and physics is not None:
            physics.close()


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


def _warm_start(model, cfg, train_set, out: Path, dist: Dist, progress: bool) -> dict:
    """gaitdrake.vae.warmstart on rank 0, its parameters broadcast to the other ranks."""
    from gaitdrake.vae.warmstart import warm_start

    rec = {}
    if dist.main:
        rec = warm_start(model, cfg, train_set, out, progress)
    if dist.world > 1:
        import torch.distributed as tdist

        for p in model.state_dict().values():
            tdist.broadcast(p, 0)
    return rec


def _n_batches(n: int, cfg) -> int:
    b = max(1, n // cfg.train.batch_size)
    return min(b, cfg.train.batches_per_epoch) if cfg.train.batches_per_epoch else b


def _append(path: Path, rec: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(rec) + "\n")


def _truncate_metrics(path: Path, iteration: int) -> None:
    """Keep the records up to `iteration` (those the checkpoint covers); drop the rest."""
    if not path.exists():
        return
    rows = read_metrics(path)[0] if iteration else []  # a torn line is dropped here too
    path.write_text("".join(json.dumps(r) + "\n" for r in rows if r["iteration"] <= iteration))

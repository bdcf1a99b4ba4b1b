"""What training and evaluation share: a run's data and windows (fixed-length, or whole
trials), its physics (and DivergenceGuard, which lets a batched gradient-free rollout continue
past an element's divergence), the torch.distributed context, and reading a run folder's
checkpoint back.

A run folder holds config.toml, checkpoint.pt (CHECKPOINT) and metrics.jsonl while training,
then what gaitdrake.vae.evaluate.finalize writes.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as tdist
from torch.utils.data import Dataset, Subset, default_collate

from gaitdrake.body.skeleton import Subject
from gaitdrake.data.dataset import WindowDataset, prepare, split_by_subject
from gaitdrake.data.synth import default_corpus
from gaitdrake.errors import DataError, DivergenceError
from gaitdrake.io.mocap import read_batch
from gaitdrake.physics.bridge import Physics
from gaitdrake.vae import config as config_mod
from gaitdrake.vae.model import GaitVAE

CHECKPOINT = "checkpoint.pt"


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
    if not tdist.is_initialized():
        tdist.init_process_group("gloo")
    return Dist(tdist.get_rank(), tdist.get_world_size())


def load_data(cfg, strict: bool = False) -> tuple[list, list, list]:
    """The run's data: (train, val, test) lists of gaitdrake.data.dataset.Prepared, split by
    subject. Unusable files among cfg.data.paths are reported on stderr and skipped (strict:
    a DataError instead)."""
    if cfg.data.source == "synth":
        trials = default_corpus(cfg.data.cache_dir or None)
    else:
        trials = read_batch(cfg.data.paths, strict=strict).trials
    prepared = prepare(trials, dt=cfg.model.dt)
    return split_by_subject(prepared, cfg.data.split, cfg.data.split_seed)


def windows(prepared: list, length: int, cfg, cap: int = 0, seed: int = 0):
    """WindowDataset of `length` frames (stride from cfg.data), optionally capped to `cap`
    windows chosen by a seeded shuffle (kept in their original order)."""
    ds = WindowDataset(prepared, length, cfg.data.stride or length)
    if cap and len(ds) > cap:
        keep = np.sort(np.random.default_rng(seed).permutation(len(ds))[:cap])
        ds = Subset(ds, keep.tolist())
    return ds


class WholeTrials(Dataset):
    """One window per trial, from its first to its last frame at the trials' dt (so items
    differ in length: batch only items of equal length). Items are WindowDataset's with
    trial = index into `prepared`, start = 0, index = position here. Trials shorter than
    `min_frames`, or with less than half of their marker frames valid, are skipped (`skipped`)."""

    def __init__(self, prepared: list, min_frames: int = 3):
        self.prepared = prepared
        self.trials = [k for k, p in enumerate(prepared) if p.num_frames >= min_frames
                       and len(WindowDataset([p], p.num_frames)) == 1]
        self.skipped = len(prepared) - len(self.trials)

    def __len__(self) -> int:
        return len(self.trials)

    def __getitem__(self, i: int) -> dict:
        k = self.trials[i]
        item = WindowDataset([self.prepared[k]], self.prepared[k].num_frames)[0]
        item.update(trial=k, start=0, index=i)
        return item


class DivergenceGuard:
    """A stand-in for a Physics in one gradient-free batched rollout of `batch` elements.

    step(x, u, t=k) takes the step on the physics' gradient-free path (Physics.step_array) for
    the elements that have not diverged. When the batched step raises DivergenceError, the
    elements are stepped one by one: each that raises is marked diverged at step k (step_of[b]
    = k, reason[b] = what left the bounds) and, from then on, returned unchanged (its state
    frozen at frame k, the last one inside the bounds) and never stepped again. So one element's
    divergence neither stops the batch nor changes the others' results (the physics steps
    elements independently). Frames after step_of[b] are not simulation: score and write only
    frames 0..step_of[b]. Every other attribute is the wrapped physics' (markers, dt, ...).
    """

    def __init__(self, physics, batch: int):
        self.physics = physics
        self.step_of = np.full(batch, -1)  # -1: not diverged
        self.reason = [""] * batch

    def __getattr__(self, name):
        return getattr(self.physics, name)

    @property
    def diverged(self) -> np.ndarray:
        """[batch] bool: which elements diverged."""
        return self.step_of >= 0

    def step(self, x: torch.Tensor, u: torch.Tensor, *, t: int = 0) -> torch.Tensor:
        """x [B, 42], u [B, 15] (N m) -> x_next [B, 42] float64, gradient-free."""
        xn = np.asarray(x.detach().numpy() if torch.is_tensor(x) else x, dtype=np.float64)
        un = np.asarray(u.detach().numpy() if torch.is_tensor(u) else u, dtype=np.float64)
        if xn.shape[0] != len(self.step_of):
            raise ValueError(f"DivergenceGuard for {len(self.step_of)} elements got {xn.shape[0]}")
        out = xn.copy()
        live = np.flatnonzero(self.step_of < 0)
        if live.size:
            try:
                out[live] = self.physics.step_array(xn[live], un[live], t=t)
            except DivergenceError:
                for b in live:
                    try:
                        out[b] = self.physics.step_array(xn[b:b + 1], un[b:b + 1], t=t)[0]
                    except DivergenceError as e:
                        self.step_of[b], self.reason[b] = t, divergence_reason(e)
        return torch.from_numpy(out)


def divergence_reason(e: DivergenceError) -> str:
    """The message of a DivergenceError without its "batch element b: " part (the element is
    the caller's to name): "step 3, foot sphere ... penetrates the ground by 6.1 cm ..."."""
    step, sep, rest = str(e).partition(", batch element ")
    if not sep:
        return str(e)
    return f"{step}, {rest.partition(': ')[2]}"


def collate(items: list[dict]) -> dict:
    """A batch (dict of stacked tensors) from dataset items."""
    return default_collate(items)


def make_physics(cfg, dist: Dist):
    """The bridge for the physics model (None for the kinematic baseline). Under torchrun each
    rank steps in-process: the ranks are the parallelism."""
    if cfg.model.kind != "physics":
        return None
    workers = 0 if dist.world > 1 else cfg.train.workers
    return Physics(Subject(cfg.model.height_m, cfg.model.mass_kg), cfg.model.dt, workers=workers)


def read_checkpoint(path: Path) -> tuple[dict, "config_mod.RunConfig"]:
    """(checkpoint dict, its RunConfig) from a checkpoint file; DataError if unreadable."""
    try:
        ck = torch.load(path, map_location="cpu", weights_only=False)
        return ck, config_mod.from_dict(ck["config"])
    except Exception as e:  # noqa: BLE001 - any failure to read is the file's fault
        raise DataError(f"{path}: unreadable checkpoint ({e})") from None


def load_model(run_dir: str | Path):
    """(model in eval mode, RunConfig, checkpoint dict) from RUN_DIR/checkpoint.pt."""
    path = Path(run_dir) / CHECKPOINT
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no checkpoint (is {run_dir} a training run folder?)")
    ck, cfg = read_checkpoint(path)
    model = GaitVAE(cfg.model)
    model.load_state_dict(ck["model"])
    model.eval()
    return model, cfg, ck

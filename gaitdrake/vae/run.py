"""What training and evaluation share: a run's data and windows, its physics, the
torch.distributed context, and reading a run folder's checkpoint back.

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
from torch.utils.data import Subset, default_collate

from gaitdrake.body.skeleton import Subject
from gaitdrake.data.dataset import WindowDataset, prepare, split_by_subject
from gaitdrake.data.synth import default_corpus
from gaitdrake.errors import DataError
from gaitdrake.io.mocap import read_trials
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


def load_data(cfg) -> tuple[list, list, list]:
    """The run's data: (train, val, test) lists of gaitdrake.data.dataset.Prepared, split by subject."""
    if cfg.data.source == "synth":
        trials = default_corpus(cfg.data.cache_dir or None)
    else:
        trials = [t for p in cfg.data.paths for t in read_trials(p)]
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

"""Trials -> training data: gaps filled, resampled to the simulation step, model marker order,
velocities, cycles; subject-wise splits; torch Datasets of fixed-length windows and of cycles.

Every array is in SI units in the model's world frame: x [T, 20, 3] marker positions (m) in
`gaitdrake.body.skeleton.MARKERS` order, xdot [T, 20, 3] (m/s), mask [T, 20] bool.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import torch

from gaitdrake.data.cycles import Cycle, detect_cycles, fill_gaps, marker_velocities, resample
from gaitdrake.errors import DataError
from gaitdrake.io.records import Trial
from gaitdrake.body.skeleton import MARKERS


@dataclass(frozen=True)
class Prepared:
    """One trial ready for training.

    trial: the gap-filled, resampled Trial (its own marker order, notes say what was done)
    x: [T, 20, 3] marker positions (m), skeleton.MARKERS order, NaN where masked
    xdot: [T, 20, 3] marker velocities (m/s), NaN where the differentiator's window touches a gap
    mask: [T, 20] bool, True = measured or interpolated (trial.interpolated says which)
    cycles: strides found in the trial (times in s from its first frame)
    subject: subject id used for splits; dt: frame step (s)
    """

    trial: Trial
    x: np.ndarray
    xdot: np.ndarray
    mask: np.ndarray
    cycles: list[Cycle]
    subject: str
    dt: float

    @property
    def num_frames(self) -> int:
        return self.x.shape[0]

    def mean_cadence(self) -> float:
        """Mean cadence of the trial's cycles (steps/min), NaN without cycles."""
        return float(np.mean([c.cadence_steps_per_min for c in self.cycles])) if self.cycles else math.nan

    def mean_speed(self) -> float:
        """Mean speed of the trial's cycles (m/s), NaN without cycles."""
        return float(np.mean([c.speed_m_s for c in self.cycles])) if self.cycles else math.nan

    def cycle_at(self, t: float) -> Cycle | None:
        """The cycle containing time t (s) whose midpoint is closest to t, or None."""
        inside = [c for c in self.cycles if c.start_s <= t <= c.end_s]
        return min(inside, key=lambda c: abs(0.5 * (c.start_s + c.end_s) - t)) if inside else None


def _subject_of(trial: Trial, k: int) -> str:
    if trial.subject:
        return trial.subject
    if trial.source:
        return trial.source
    raise DataError(f"trial #{k}: neither subject nor source is set; a subject id is needed for splits")


def to_model_markers(trial: Trial) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Reorder a trial's markers to skeleton.MARKERS.

    Returns (x [T, 20, 3] (m, NaN where masked), mask [T, 20] bool, names of model markers the
    trial lacks, which are fully masked).
    """
    T = trial.num_frames
    x = np.full((T, len(MARKERS), 3), np.nan)
    mask = np.zeros((T, len(MARKERS)), bool)
    missing = []
    for j, name in enumerate(MARKERS):
        if name in trial.marker_names:
            i = trial.marker_names.index(name)
            mask[:, j] = trial.mask[:, i]
            x[:, j] = np.where(trial.mask[:, i, None], trial.p_WM[:, i], np.nan)
        else:
            missing.append(name)
    return x, mask, missing


def prepare(trials: list[Trial], dt: float = 0.005, *, max_gap_s: float = 0.1) -> list[Prepared]:
    """Fill short gaps, detect cycles, resample to dt (s), reorder to MARKERS, differentiate.

    Cycles are detected on the gap-filled trial at its own rate (events are times, unaffected by
    resampling). A trial without any valid model marker raises DataError naming it.
    """
    out = []
    for k, trial in enumerate(trials):
        subject = _subject_of(trial, k)
        filled = fill_gaps(trial, max_gap_s)
        cycles = detect_cycles(filled)
        res = resample(filled, dt)
        x, mask, missing = to_model_markers(res)
        if not mask.any():
            raise DataError(f"{trial.source or subject}: no valid frame of any model marker "
                            f"({', '.join(MARKERS)})")
        if missing:
            res = replace(res, notes=res.notes + (
                f"prepare: model marker(s) absent from the trial, fully masked: {', '.join(missing)}",))
        xdot = marker_velocities(x, mask, dt)
        out.append(Prepared(trial=res, x=x, xdot=xdot, mask=mask, cycles=cycles,
                            subject=subject, dt=dt))
    return out


def split_by_subject(items, fractions=(0.7, 0.15, 0.15), seed: int = 0) -> tuple[list, list, list]:
    """Train/validation/test split by subject id, deterministic given `seed`.

    items: Prepared or Trial objects (anything with a non-empty `.subject`). Subjects are sorted,
    shuffled with numpy's default_rng(seed) and dealt by `fractions`; no subject is in two
    splits, and with >= 3 subjects every split gets at least one. Items keep their input order.
    """
    f = np.asarray(fractions, float)
    if f.shape != (3,) or np.any(f < 0) or not f.sum() > 0:
        raise ValueError(f"fractions {fractions} must be three non-negative numbers")
    f = f / f.sum()
    ids = []
    for k, it in enumerate(items):
        s = getattr(it, "subject", "")
        if not s:
            raise DataError(f"item #{k} has no subject id")
        ids.append(s)
    subjects = sorted(set(ids))
    n = len(subjects)
    order = [subjects[i] for i in np.random.default_rng(seed).permutation(n)]
    counts = np.floor(f * n).astype(int)
    while counts.sum() < n:  # hand leftovers to the split furthest below its share
        counts[np.argmax(f * n - counts)] += 1
    if n >= 3:
        for i in range(3):
            while counts[i] == 0 and f[i] > 0:
                counts[np.argmax(counts)] -= 1
                counts[i] += 1
    bounds = np.cumsum(counts)
    which = {s: int(np.searchsorted(bounds, i, side="right")) for i, s in enumerate(order)}
    out = ([], [], [])
    for it, s in zip(items, ids):
        out[which[s]].append(it)
    return out


def _item(x, xdot, mask, cadence, speed, subject, index) -> dict:
    ok_v = mask & np.isfinite(xdot).all(axis=-1)
    return dict(
        x=torch.from_numpy(np.where(mask[..., None], np.nan_to_num(x), 0.0)),
        xdot=torch.from_numpy(np.where(ok_v[..., None], np.nan_to_num(xdot), 0.0)),
        mask=torch.from_numpy(mask.copy()),
        xdot_mask=torch.from_numpy(ok_v),
        cadence=torch.tensor(float(cadence), dtype=torch.float64),
        speed=torch.tensor(float(speed), dtype=torch.float64),
        subject=subject, index=int(index),
    )


class WindowDataset(torch.utils.data.Dataset):
    """Fixed-length windows of `length` frames every `stride` frames (default: `length`).

    Item: dict(x [T, 20, 3] float64 (m, 0 where mask False), xdot [T, 20, 3] (m/s, 0 where
    xdot_mask False), mask [T, 20] bool, xdot_mask [T, 20] bool, cadence (steps/min of the cycle
    holding the window's centre, else the trial's mean, NaN for a trial without cycles), speed
    (m/s, same rule), subject str, index int, plus trial (index into `prepared`) and start
    (first frame)). Windows with less than `min_valid` of their marker frames valid are skipped,
    and counted in `skipped`.
    """

    def __init__(self, prepared: list[Prepared], length: int, stride: int | None = None, *,
                 min_valid: float = 0.5):
        if length < 1:
            raise ValueError(f"window length {length} must be >= 1")
        stride = length if stride is None else stride
        if stride < 1:
            raise ValueError(f"stride {stride} must be >= 1")
        self.prepared = prepared
        self.length = length
        self.windows: list[tuple[int, int]] = []
        self.skipped = 0
        for k, p in enumerate(prepared):
            for s in range(0, p.num_frames - length + 1, stride):
                if p.mask[s:s + length].mean() >= min_valid:
                    self.windows.append((k, s))
                else:
                    self.skipped += 1

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, i: int) -> dict:
        k, s = self.windows[i]
        p = self.prepared[k]
        sl = slice(s, s + self.length)
        c = p.cycle_at((s + 0.5 * (self.length - 1)) * p.dt)
        cadence = c.cadence_steps_per_min if c else p.mean_cadence()
        speed = c.speed_m_s if c else p.mean_speed()
        item = _item(p.x[sl], p.xdot[sl], p.mask[sl], cadence, speed, p.subject, i)
        item.update(trial=k, start=s)
        return item


def _resample_cycle(p: Prepared, c: Cycle, steps: int):
    """x, xdot [steps, 20, 3] and mask [steps, 20] of cycle c at `steps` evenly spaced times."""
    t = np.linspace(c.start_s, c.end_s, steps) / p.dt
    k0 = np.clip(np.floor(t).astype(int), 0, p.num_frames - 1)
    k1 = np.clip(k0 + 1, 0, p.num_frames - 1)
    w = (t - k0)[:, None, None]
    mask = p.mask[k0] & p.mask[k1]  # conservative: both neighbours valid
    x = (1 - w) * p.x[k0] + w * p.x[k1]
    xdot = (1 - w) * p.xdot[k0] + w * p.xdot[k1]
    return x, xdot, mask


class CycleDataset(torch.utils.data.Dataset):
    """Whole cycles (strides), one item each, both sides, in trial order.

    mode "resample": each cycle linearly resampled to `steps` frames from strike to strike
    (the time axis is then percent of cycle, velocities stay in m/s). mode "pad": frames at the
    trial's dt from the strike, padded with mask False up to `steps` (default: the longest cycle);
    a cycle longer than `steps` raises DataError rather than being cut. Items carry the keys of
    WindowDataset (cadence and speed of the cycle itself) plus trial, side, start_s, end_s.
    """

    def __init__(self, prepared: list[Prepared], steps: int | None = 100, *, mode: str = "resample"):
        if mode not in ("resample", "pad"):
            raise ValueError(f"mode {mode!r} is neither 'resample' nor 'pad'")
        self.prepared = prepared
        self.mode = mode
        self.cycles = [(k, c) for k, p in enumerate(prepared) for c in p.cycles
                       if c.end_s <= (p.num_frames - 1) * p.dt + 1e-9]
        if mode == "pad":
            lengths = [self._frames(prepared[k], c)[1] - self._frames(prepared[k], c)[0]
                       for k, c in self.cycles]
            longest = max(lengths, default=0)
            if steps is None:
                steps = longest
            elif longest > steps:
                k, c = self.cycles[int(np.argmax(lengths))]
                raise DataError(f"{prepared[k].trial.source or prepared[k].subject}: cycle "
                                f"{c.side} at {c.start_s:.3f} s has {longest} frames > steps={steps}")
        if steps is None or steps < 2:
            raise ValueError(f"steps {steps} must be >= 2")
        self.steps = steps

    @staticmethod
    def _frames(p: Prepared, c: Cycle) -> tuple[int, int]:
        return int(round(c.start_s / p.dt)), int(round(c.end_s / p.dt)) + 1

    def __len__(self) -> int:
        return len(self.cycles)

    def __getitem__(self, i: int) -> dict:
        k, c = self.cycles[i]
        p = self.prepared[k]
        if self.mode == "resample":
            x, xdot, mask = _resample_cycle(p, c, self.steps)
        else:
            a, b = self._frames(p, c)
            b = min(b, p.num_frames)
            x = np.full((self.steps, len(MARKERS), 3), np.nan)
            xdot = np.full_like(x, np.nan)
            mask = np.zeros((self.steps, len(MARKERS)), bool)
            x[:b - a], xdot[:b - a], mask[:b - a] = p.x[a:b], p.xdot[a:b], p.mask[a:b]
        item = _item(x, xdot, mask, c.cadence_steps_per_min, c.speed_m_s, p.subject, i)
        item.update(trial=k, side=c.side, start_s=c.start_s, end_s=c.end_s)
        return item

"""Marker sanity: physically impossible samples become gaps before anything downstream sees them.

A damaged or mislabelled recording can hold samples no body produces: a coordinate kilometres
from the rest of the capture (a corrupted float), a marker that teleports between two frames (a
label swap, a bit flip in the data block), or a non-finite value. `mask_impossible` sets such
samples to NaN in place, so that the reader's mask (gaitdrake.io.mocap.to_trial) treats them as
gaps and neither inverse kinematics nor training ever uses them, and returns notes saying what was
masked, per marker.

Bounds:
- MAX_DISTANCE_M = 50 m from the median of all valid samples of the trial: the largest optical
  capture volumes (sports halls, long overground walkways) span about 20-30 m, so a sample further
  than 50 m from the centre of the capture cannot be a marker in that volume.
- MAX_SPEED_M_S = 30 m/s between consecutive valid samples of one marker: the fastest human
  segment endpoints (the hand in overarm throwing, the foot in a kick) peak at about 20-25 m/s;
  in gait the swing foot stays below about 6 m/s. Measurement noise adds noise / frame interval
  (1 mm at 1000 Hz: 1 m/s), far below the bound.

A jump does not say which side of it is wrong. The samples of a marker are cut into runs at every
jump; the longest run is kept, and runs on either side are kept when they are reachable from the
last kept sample at no more than MAX_SPEED_M_S (so a one-frame spike is removed and the trajectory
on both sides of it is kept, while after a step to an offset position the shorter side goes).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

MAX_DISTANCE_M = 50.0
MAX_SPEED_M_S = 30.0


def mask_impossible(p: np.ndarray, rate_hz: float, names: Sequence[str]) -> list[str]:
    """Set impossible samples of p [T, M, 3] (m, any fixed lab frame) to NaN, in place.

    names: [M] marker names for the notes. -> notes (empty when nothing was masked).
    Non-finite samples become NaN (they are gaps already); samples further than MAX_DISTANCE_M
    from the median of all finite samples, and the runs that a jump faster than MAX_SPEED_M_S
    separates from a marker's main trajectory, are masked and reported.
    """
    notes = []
    finite_before = int(np.isfinite(p).all(axis=2).sum())
    nonfinite = ~np.isfinite(p).all(axis=2) & ~np.isnan(p).all(axis=2)
    p[~np.isfinite(p).all(axis=2)] = np.nan
    if nonfinite.any():
        notes.append("non-finite marker coordinates masked as gaps: "
                     + _per_marker(nonfinite, names))
    far = _far_samples(p)
    p[far] = np.nan
    if far.any():
        notes.append(f"marker samples more than {MAX_DISTANCE_M:g} m from the trial's median "
                     f"position masked as gaps: {_per_marker(far, names)}")
    jumps = np.zeros(p.shape[:2], bool)
    for m in range(p.shape[1]):
        jumps[:, m] = _jump_runs(p[:, m], rate_hz)
    p[jumps] = np.nan
    if jumps.any():
        notes.append(f"marker samples separated from the marker's trajectory by a jump faster "
                     f"than {MAX_SPEED_M_S:g} m/s masked as gaps: {_per_marker(jumps, names)}")
    if far.sum() + jumps.sum() > 0.5 * finite_before:
        notes.append("most marker samples are physically impossible: check the file's length "
                     "units")
    return notes


def _per_marker(bad: np.ndarray, names: Sequence[str]) -> str:
    counts = bad.sum(axis=0)
    return ", ".join(f"{names[m]} {int(n)}" for m, n in enumerate(counts) if n)


def _far_samples(p: np.ndarray) -> np.ndarray:
    """[T, M] bool: finite samples further than MAX_DISTANCE_M from the median finite sample."""
    ok = np.isfinite(p).all(axis=2)
    if not ok.any():
        return np.zeros(p.shape[:2], bool)
    centre = np.median(p[ok], axis=0)
    dist = np.linalg.norm(np.where(ok[..., None], p, centre) - centre, axis=2)
    return ok & (dist > MAX_DISTANCE_M)


def _jump_runs(x: np.ndarray, rate_hz: float) -> np.ndarray:
    """One marker's x [T, 3] -> [T] bool, the samples in runs not reachable from its longest run."""
    idx = np.flatnonzero(np.isfinite(x).all(axis=1))
    out = np.zeros(len(x), bool)
    if len(idx) < 2:
        return out
    P = x[idx]
    fast = _speed(P[:-1], P[1:], idx[:-1], idx[1:], rate_hz) > MAX_SPEED_M_S
    if not fast.any():
        return out
    starts = np.concatenate([[0], np.flatnonzero(fast) + 1])
    ends = np.concatenate([starts[1:], [len(idx)]])  # run r: P[starts[r]:ends[r]]
    anchor = int(np.argmax(ends - starts))
    keep = np.zeros(len(starts), bool)
    keep[anchor] = True
    last = ends[anchor] - 1
    for r in range(anchor + 1, len(starts)):
        if _speed(P[last], P[starts[r]], idx[last], idx[starts[r]], rate_hz) <= MAX_SPEED_M_S:
            keep[r], last = True, ends[r] - 1
    first = starts[anchor]
    for r in range(anchor - 1, -1, -1):
        if _speed(P[ends[r] - 1], P[first], idx[ends[r] - 1], idx[first], rate_hz) <= MAX_SPEED_M_S:
            keep[r], first = True, starts[r]
    for r in np.flatnonzero(~keep):
        out[idx[starts[r]:ends[r]]] = True
    return out


def _speed(a, b, ia, ib, rate_hz: float):
    """Speed (m/s) from sample a at frame ia to sample b at frame ib (arrays or single samples)."""
    return np.linalg.norm(np.asarray(b) - np.asarray(a), axis=-1) * rate_hz / (np.asarray(ib) - ia)

"""The records that cross module boundaries: a measured `Trial`, a simulated `Rollout`, and a
training run's metrics.jsonl (`read_metrics`).

Both are frozen dataclasses of numpy arrays in SI units and the model's world frame (Z up, X the
walking direction, Y left). Readers (gaitdrake.io.mocap) make Trials; the physics makes Rollouts;
recording, audit, evaluation and tracking consume both.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gaitdrake.errors import DataError


@dataclass(frozen=True)
class GaitEvent:
    """A gait event: side "l"/"r", kind "foot_strike"/"foot_off", time (s from the first frame)."""

    side: str
    kind: str
    time_s: float


@dataclass(frozen=True)
class ForcePlates:
    """Force plates at their own rate, in the model frame (Z up, X forward); sample 0 is the
    trial's first frame.

    grf [P, T, 3]: the force ON THE BODY (the ground reaction, vertical component positive while
    loaded) (N); cop [P, T, 3] centre of pressure (m), NaN where the plate is unloaded;
    free_moment [P, T] vertical free moment on the body (N m); rate_hz. P = number of plates.
    Readers set grf and free_moment to 0 where unloaded (|vertical force| < 20 N).
    """

    grf: np.ndarray
    cop: np.ndarray
    free_moment: np.ndarray
    rate_hz: float

    @property
    def loaded(self) -> np.ndarray:
        """[P, T] bool: samples with a defined centre of pressure."""
        return np.isfinite(self.cop).all(axis=2)


@dataclass(frozen=True)
class Trial:
    """Motion capture in the model's frame.

    marker_names: [M] model marker names (gaitdrake.body.skeleton.MARKERS subset, file order kept)
    p_WM: [T, M, 3] marker positions (m); entries where `mask` is False are NaN
    mask: [T, M] bool, True = measured (or interpolated, see `interpolated`)
    interpolated: [T, M] bool, True = filled by interpolation across a short gap
    rate_hz: frame rate (Hz)
    height_m, mass_kg: subject metadata when known (None otherwise)
    events: gait events; force_plates: optional; source: the file it came from
    notes: what the reader did (unit conversion, axes, treadmill, masking), for reports
    """

    marker_names: tuple[str, ...]
    p_WM: np.ndarray
    mask: np.ndarray
    rate_hz: float
    interpolated: np.ndarray | None = None
    height_m: float | None = None
    mass_kg: float | None = None
    subject: str = ""
    events: tuple[GaitEvent, ...] = ()
    force_plates: ForcePlates | None = None
    source: str = ""
    notes: tuple[str, ...] = ()

    def __post_init__(self):
        T, M = self.mask.shape
        if self.p_WM.shape != (T, M, 3):
            raise DataError(f"{self.source}: p_WM shape {self.p_WM.shape} != mask shape {(T, M)} x 3")
        if len(self.marker_names) != M:
            raise DataError(f"{self.source}: {len(self.marker_names)} names for {M} markers")
        if not self.rate_hz > 0:
            raise DataError(f"{self.source}: rate {self.rate_hz} Hz is not positive")

    @property
    def num_frames(self) -> int:
        return self.p_WM.shape[0]

    @property
    def duration_s(self) -> float:
        return (self.num_frames - 1) / self.rate_hz

    def times(self) -> np.ndarray:
        """[T] frame times (s)."""
        return np.arange(self.num_frames) / self.rate_hz


ROLLOUT_KEYS = ("x", "u", "contact_force", "contact_point", "markers", "dt")


@dataclass(frozen=True)
class Rollout:
    """A simulated trajectory (ours or tracked), saved as `.npz`.

    x: [T+1, 42] states [q, v] (gaitdrake.body.skeleton.StateLayout)
    u: [T, 15] joint torques (N m), JOINTS order
    contact_force: [T, 8, 3] force on each foot sphere from the ground, world frame (N), step k
        applies over (t_k, t_{k+1}]; zero when not in contact
    contact_point: [T, 8, 3] contact point per sphere, world frame (m); NaN when not in contact
    markers: [T+1, M, 3] simulated marker positions (m) (after scaling, if any)
    dt: time step (s); height_m, mass_kg: the simulated subject
    marker_names: [M]; measured: optional [T+1, M, 3] data the rollout reconstructs (m)
    """

    x: np.ndarray
    u: np.ndarray
    contact_force: np.ndarray
    contact_point: np.ndarray
    markers: np.ndarray
    dt: float
    height_m: float = 1.75
    mass_kg: float = 75.0
    marker_names: tuple[str, ...] = ()
    measured: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        T = self.u.shape[0]
        if self.x.shape[0] != T + 1 or self.markers.shape[0] != T + 1:
            raise DataError(f"rollout: x has {self.x.shape[0]} and markers {self.markers.shape[0]}"
                            f" frames for {T} torque steps (expected {T + 1})")
        if self.contact_force.shape[:1] != (T,) or self.contact_point.shape[:1] != (T,):
            raise DataError("rollout: contact arrays must have one entry per step")

    def times(self) -> np.ndarray:
        """[T+1] state times (s)."""
        return np.arange(self.x.shape[0]) * self.dt

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        extra = {} if self.measured is None else {"measured": self.measured}
        np.savez_compressed(path, x=self.x, u=self.u, contact_force=self.contact_force,
                            contact_point=self.contact_point, markers=self.markers,
                            dt=self.dt, height_m=self.height_m, mass_kg=self.mass_kg,
                            marker_names=np.array(self.marker_names, dtype=str), **extra)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "Rollout":
        path = Path(path)
        if not path.is_file():
            raise DataError(f"{path}: no such rollout file")
        try:
            z = np.load(path, allow_pickle=False)
        except Exception as e:  # corrupt zip, not an npz
            raise DataError(f"{path}: not a readable .npz rollout ({e})") from None
        missing = [k for k in ROLLOUT_KEYS if k not in z.files]
        if missing:
            raise DataError(f"{path}: not a gaitdrake rollout, missing field(s) {missing}")
        return cls(x=z["x"], u=z["u"], contact_force=z["contact_force"],
                   contact_point=z["contact_point"], markers=z["markers"], dt=float(z["dt"]),
                   height_m=float(z["height_m"]) if "height_m" in z.files else 1.75,
                   mass_kg=float(z["mass_kg"]) if "mass_kg" in z.files else 75.0,
                   marker_names=tuple(str(s) for s in z["marker_names"]) if "marker_names" in z.files else (),
                   measured=z["measured"] if "measured" in z.files else None)


def read_metrics(path: str | Path) -> tuple[list[dict], int]:
    """Rows of a training run's metrics.jsonl (one JSON object per line: kind "train" per
    iteration, "val" per epoch, "warm_start" once; each with an integer "iteration") ->
    (rows in file order, number of lines skipped as unreadable, e.g. the torn last line of a
    run killed mid-write). A missing file gives ([], 0). A "warm_start" row without an
    iteration (written by gaitdrake before it had one) is read as iteration 0, where the trainer
    now puts it."""
    path = Path(path)
    if not path.is_file():
        return [], 0
    rows, bad = [], 0
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            bad += 1
            continue
        if isinstance(row, dict) and row.get("kind") == "warm_start" and "iteration" not in row:
            row["iteration"] = 0
        if isinstance(row, dict) and isinstance(row.get("iteration"), int):
            rows.append(row)
        else:
            bad += 1
    return rows, bad

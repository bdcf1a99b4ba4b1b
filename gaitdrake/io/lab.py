"""What a file reader hands over: a recording in the file's own lab axes and labels (metres)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LabPlates:
    """Force plates in lab axes, sample 0 at the trial's first frame: grf [P, Ta, 3] (N) and
    free_moment [P, Ta, 3] (N m) as the channels give them (read as the force on the subject; the
    sign is checked against gravity in the model frame, gaitdrake.io.plates.to_model), 0 where
    unloaded; cop [P, Ta, 3] (m, NaN where unloaded); rate_hz (analog rate)."""

    grf: np.ndarray
    cop: np.ndarray
    free_moment: np.ndarray
    rate_hz: float


def blank_gaps(xyz: np.ndarray) -> None:
    """Set the marker gaps of xyz [T, N, 3] (m) to NaN, in place. A gap is a
    non-finite sample or one exactly at (0, 0, 0), the C3D/TRC convention for an unlabelled frame
    (a real marker sits there with probability zero)."""
    gap = ~np.isfinite(xyz).all(axis=2) | np.all(xyz == 0.0, axis=2)
    xyz[gap] = np.nan


@dataclass(frozen=True)
class LabRecording:
    """What a file reader hands over: labels as in the file, p_LM [T, N, 3] (m, lab axes, NaN at
    gaps), channel_kind [N] (None = marker, else 'angles'/'forces'/'virtual'/...), rate_hz,
    units_in_file, events (s from the first frame), optional plates, subject metadata, notes,
    start_time_s (the file's time of its first frame, e.g. a TRC Time column's first value)."""

    labels: tuple[str, ...]
    channel_kind: tuple[str | None, ...]
    p_LM: np.ndarray
    rate_hz: float
    units_in_file: str
    events: tuple = ()
    plates: LabPlates | None = None
    height_m: float | None = None
    mass_kg: float | None = None
    subject: str = ""
    source: str = ""
    notes: tuple[str, ...] = ()
    format: str = ""
    default_mapping: dict | None = None  # a reader's protocol table (Lencioni: LAMB)
    start_time_s: float = 0.0

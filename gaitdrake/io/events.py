"""Gait events from a C3D EVENT group, as labs actually write it.

- Side: from EVENT:CONTEXTS ("Left"/"Right"/"L"/"R"); where CONTEXTS is missing or not a side
  (Qualisys writes none), from the label's prefix or suffix: L/R/Left/Right ("LHS", "Right Foot
  Off", "FS_L").
- Kind: foot strike = Foot Strike, Foot Strike1/2, Heel Strike, Foot Contact, Initial Contact,
  HS, FS, IC; foot off = Foot Off, Toe Off, TO, FO (case and separators ignored).
- TIMES: [2, n] (minutes, seconds); ezc3d may return it flattened to 2n values, read as pairs.
- Times are absolute capture times in the C3D convention (the trial starts at
  TRIAL:ACTUAL_START_FIELD); some writers store them relative to the first frame. They are read
  as relative (with a note) only when that puts every event inside the trial's frames and the
  capture-time reading does not.
"""
from __future__ import annotations

import re

import numpy as np

from gaitdrake.io.records import GaitEvent

_STRIKE = {"foot strike", "heel strike", "foot contact", "initial contact", "heel contact",
           "strike", "contact", "hs", "fs", "ic"}
_OFF = {"foot off", "toe off", "off", "to", "fo"}
_SIDES = {"left": "l", "l": "l", "right": "r", "r": "r"}
_PREFIX = re.compile(r"^(left|right|l|r)[\s_\-.:]*(.+)$", re.IGNORECASE)
_SUFFIX = re.compile(r"^(.+?)[\s_\-.:]*(left|right|l|r)$", re.IGNORECASE)


def event_kind(text: str) -> str | None:
    """'Foot Strike2' / 'heel_strike' / 'HS' -> 'foot_strike'; 'Toe Off' / 'FO' -> 'foot_off'."""
    t = re.sub(r"[\s_\-.:]+", " ", text.lower()).strip()
    t = re.sub(r"\s*\d+$", "", t)
    return "foot_strike" if t in _STRIKE else "foot_off" if t in _OFF else None


def parse_event(context: str, label: str) -> tuple[str | None, str | None]:
    """-> (side 'l'/'r' or None, kind or None) from one event's context and label."""
    side = _SIDES.get(context.strip().lower())
    kind = event_kind(label)
    if kind is not None and side is not None:
        return side, kind
    for pattern, s_group, k_group in ((_PREFIX, 1, 2), (_SUFFIX, 2, 1)):
        m = pattern.match(label.strip())
        if m and event_kind(m.group(k_group)) is not None:
            return side or _SIDES[m.group(s_group).lower()], event_kind(m.group(k_group))
    return side, kind


def event_times(times, n: int, notes: list[str] | None = None) -> np.ndarray | None:
    """EVENT:TIMES as [n] seconds: (minutes, seconds) pairs from a [2, n], [n, 2] or flattened
    array; None if it holds fewer than n pairs. A flattened or transposed array is noted."""
    a = np.asarray(times if times is not None else [], dtype=float)
    shape = a.shape
    if a.ndim == 1 and a.size % 2 == 0:
        a = a.reshape(2, -1, order="F")
    elif a.ndim == 2 and a.shape[0] != 2 and a.shape[1] == 2:
        a = a.T
    if notes is not None and a.shape != shape and a.size:
        notes.append(f"EVENT:TIMES came as {list(shape)} (ezc3d flattens it): read as "
                     "(minutes, seconds) pairs")
    if a.ndim != 2 or a.shape[0] != 2 or a.shape[1] < n:
        return None
    return 60.0 * a[0, :n] + a[1, :n]


def choose_origin(t: np.ndarray, t0: float, duration: float, notes: list[str]) -> np.ndarray:
    """Times (s) -> s from the first frame: absolute capture times minus t0, unless reading them
    as relative to the first frame puts all of them inside [0, duration] and the absolute reading
    does not."""
    def inside(x):
        return int(np.sum((x >= -1e-6) & (x <= duration + 1e-6)))

    absolute, relative = t - t0, t
    if t0 > 0 and inside(relative) == len(t) > inside(absolute):
        notes.append(f"EVENT: times read as relative to the first frame ({inside(relative)} of "
                     f"{len(t)} inside the trial, {inside(absolute)} as capture times from "
                     f"{t0:g} s)")
        return relative
    if t0 > 0:
        notes.append(f"EVENT: times are capture times; the trial starts at {t0:g} s "
                     "(TRIAL:ACTUAL_START_FIELD), subtracted")
    return absolute


def read_events(used, times, contexts: list[str], labels: list[str], t0: float, duration: float,
                notes: list[str]) -> tuple[GaitEvent, ...]:
    """The EVENT group (USED, TIMES, CONTEXTS, LABELS) -> gait events (s from the first frame),
    sorted by time. Unusable entries are skipped and counted in `notes`."""
    n = int(np.ravel(used)[0]) if used is not None and len(np.ravel(used)) else 0
    if n <= 0:
        return ()
    t = event_times(times, min(n, len(labels)), notes)
    if t is None or not labels:
        notes.append(f"EVENT: USED={n} but TIMES {np.shape(times)} and {len(labels)} LABELS: "
                     "events ignored")
        return ()
    if len(t) < n:
        notes.append(f"EVENT: USED={n} but only {len(t)} labelled events: {len(t)} read")
    if len(contexts) < len(t):
        notes.append("EVENT: no CONTEXTS" if not contexts else
                     f"EVENT: {len(contexts)} CONTEXTS for {len(t)} events")
        contexts = list(contexts) + [""] * (len(t) - len(contexts))
    rel = choose_origin(t, t0, duration, notes)
    out, skipped, outside = [], [], 0
    for i in range(len(t)):
        side, kind = parse_event(contexts[i], labels[i])
        if side is None or kind is None:
            skipped.append(f"{contexts[i]} {labels[i]}".strip())
            continue
        if rel[i] < -1e-6 or rel[i] > duration + 1e-6:
            outside += 1
            continue
        # float32 seconds in the file: 1e-6 s keeps the resolution, drops the tail
        out.append(GaitEvent(side=side, kind=kind, time_s=round(float(max(rel[i], 0.0)), 6)))
    if skipped:
        notes.append(f"EVENT: {len(skipped)} event(s) that are not left/right foot strike/off "
                     f"ignored: {', '.join(sorted(set(skipped)))}")
    if outside:
        notes.append(f"EVENT: {outside} event(s) outside the trial's frames ignored")
    return tuple(sorted(out, key=lambda e: e.time_s))

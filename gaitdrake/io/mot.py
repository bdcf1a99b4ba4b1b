"""OpenSim side files of a TRC trial: ground reactions (`.mot`) and the subject (scale setup XML).

A ground-reaction `.mot` is a header ending in `endheader`, a line of column names, then rows
of numbers: `time`, and per plate or foot `<prefix>force_vx/vy/vz` (N), `<prefix>force_px/py/pz`
(the point of application, m) and `<prefix>torque_x/y/z` (N m about that point: the free
moment), e.g. `ground_force_vx` and `1_ground_force_vx`, or `calcn_r_force_vx`. The columns are
the force applied TO the body, in the lab frame of the TRC it goes with (OpenSim: Y up), in SI
units. `read_mot_plates` resamples them onto the trial's frame grid (times from the TRC's first
frame) so they become plates like a C3D's; the sign is still checked against gravity
(gaitdrake.io.plates.to_model).

`grf_beside` finds the OpenSim-named file next to a TRC (`subject01_walk1_grf.mot` beside
`subject01_walk1.trc`); `subject_beside` reads the mass and height of an OpenSim scale setup
(`<mass>`, `<height>` in mm) whose name starts with the trial's subject prefix
(`subject01_Setup_Scale.xml` for `subject01_walk1.trc`).
"""
from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from gaitdrake.errors import DataError
from gaitdrake.io.c3d import height_to_m
from gaitdrake.io.lab import LabPlates
from gaitdrake.io.plates import MIN_COP_FORCE_N

GRF_SUFFIXES = ("_grf", "_GRF", "_ground_reactions", "_forces")
_FORCE = re.compile(r"^(.*?)force_v([xyz])$", re.IGNORECASE)


def read_mot(path: str | Path) -> tuple[list[str], np.ndarray]:
    """-> (column names, data [N, C]) of an OpenSim .mot/.sto file."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError:
        raise DataError(f"{path}: not a text .mot file (undecodable bytes)") from None
    end = next((i for i, ln in enumerate(lines) if ln.strip().lower() == "endheader"), None)
    if end is None or end + 1 >= len(lines):
        raise DataError(f"{path}: not an OpenSim .mot file (no 'endheader' line and column names)")
    names = [n.strip() for n in lines[end + 1].split()]
    rows = []
    for ln, line in enumerate(lines[end + 2:], start=end + 3):
        if not line.strip():
            continue
        try:
            row = [float(v) for v in line.split()]
        except ValueError:
            raise DataError(f"{path}: line {ln}: not a row of numbers") from None
        if len(row) != len(names):
            raise DataError(f"{path}: line {ln} has {len(row)} values for {len(names)} columns")
        rows.append(row)
    if not rows:
        raise DataError(f"{path}: no data rows")
    if not names or names[0].lower() != "time":
        raise DataError(f"{path}: the first column must be 'time', not {names[0] if names else ''!r}")
    return names, np.asarray(rows)


def plate_columns(names: list[str], path: Path) -> list[tuple[str, list[int], list[int], list[int] | None]]:
    """-> [(prefix, force cols xyz, point cols xyz, torque cols xyz or None)] per plate/foot."""
    idx = {n.lower(): i for i, n in enumerate(names)}
    out = []
    prefixes = []
    for n in names:
        m = _FORCE.match(n)
        if m and m.group(1).lower() not in prefixes:
            prefixes.append(m.group(1).lower())
    for pre in prefixes:
        f = [idx.get(f"{pre}force_v{a}") for a in "xyz"]
        p = [idx.get(f"{pre}force_p{a}") for a in "xyz"]
        tq = [idx.get(f"{pre}torque_{a}") for a in "xyz"]
        if None in f or None in p:
            raise DataError(f"{path}: ground reaction {pre or '(no prefix)'}: needs force_vx/vy/vz "
                            "and force_px/py/pz columns")
        out.append((pre, f, p, None if None in tq else tq))
    if not out:
        raise DataError(f"{path}: no ground-reaction columns (<prefix>force_vx ...) in the .mot")
    return out


def _rate(t: np.ndarray, frame_rate: float, path: Path) -> float:
    """Sampling rate of a (possibly rounded) time column; snapped to an integer multiple of the
    marker rate when within 1 %."""
    if len(t) < 2 or not t[-1] > t[0]:
        raise DataError(f"{path}: the time column does not increase")
    rate = (len(t) - 1) / (t[-1] - t[0])
    ratio = rate / frame_rate
    return round(ratio) * frame_rate if ratio >= 1 and abs(ratio - round(ratio)) < 0.01 * ratio else rate


def read_mot_plates(path: str | Path, frames: int, frame_rate: float, t0: float,
                    notes: list[str]) -> LabPlates:
    """A ground-reaction .mot -> LabPlates on the trial's grid: samples at t0 + k / rate for the
    trial's span (frames at frame_rate), rate the .mot's (integer multiple of frame_rate when it
    is one). Outside the .mot's times, or under MIN_COP_FORCE_N, a sample is unloaded."""
    path = Path(path)
    names, data = read_mot(path)
    t = data[:, 0]
    rate = _rate(t, frame_rate, path)
    ratio = rate / frame_rate
    n = frames * int(round(ratio)) if abs(ratio - round(ratio)) < 1e-9 else int((frames - 1) / frame_rate * rate) + 1
    grid = t0 + np.arange(n) / rate
    inside = (grid >= t[0] - 0.5 / rate) & (grid <= t[-1] + 0.5 / rate)

    def col(i):
        return np.interp(grid, t, data[:, i])

    columns = plate_columns(names, path)
    grfs, cops, frees = [], [], []
    for pre, f, p, tq in columns:
        force = np.column_stack([col(i) for i in f])
        ok = inside & (np.linalg.norm(force, axis=1) >= MIN_COP_FORCE_N)
        grfs.append(np.where(ok[:, None], force, 0.0))
        cop = np.column_stack([col(i) for i in p])
        cop[~ok] = np.nan
        cops.append(cop)
        free = np.zeros((n, 3)) if tq is None else np.column_stack([col(i) for i in tq])
        frees.append(np.where(ok[:, None], free, 0.0))
    notes.append(f"ground reactions from {path.name}: {len(grfs)} plate(s) "
                 f"({', '.join((pre or '(no prefix)').rstrip('_') for pre, *_ in columns)}), "
                 f"{rate:g} Hz, N and m in the TRC's lab axes")
    if (~inside).any():
        notes.append(f"{path.name}: {int((~inside).sum())} sample(s) of the trial's span outside "
                     "the .mot's times: unloaded")
    return LabPlates(grf=np.stack(grfs), cop=np.stack(cops), free_moment=np.stack(frees), rate_hz=rate)


def grf_beside(trc: Path) -> Path | None:
    """The OpenSim-named ground-reaction file next to a TRC (`<stem>_grf.mot`, ...), if any."""
    for suffix in GRF_SUFFIXES:
        for ext in (".mot", ".MOT", ".sto"):
            cand = trc.with_name(trc.stem + suffix + ext)
            if cand.is_file():
                return cand
    return None


def subject_beside(trc: Path) -> tuple[float | None, float | None, Path] | None:
    """(mass kg, height m, file) from an OpenSim scale setup beside the TRC named after its
    subject prefix (`subject01_*Scale*.xml` for `subject01_walk1.trc`), None if there is none."""
    prefix = trc.stem.split("_")[0]
    if not prefix:
        return None
    for cand in sorted(trc.parent.glob(f"{prefix}_*.xml")):
        if "scale" not in cand.name.lower():
            continue
        try:
            root = ET.parse(cand).getroot()
        except (ET.ParseError, OSError):
            continue
        mass = _xml_number(root, "mass")
        height = _xml_number(root, "height")
        if mass is not None:
            return mass, None if height is None else height_to_m(height), cand
    return None


def _xml_number(root, tag: str) -> float | None:
    el = root.find(f".//{tag}")
    try:
        v = float(el.text) if el is not None and el.text else None
    except ValueError:
        return None
    return v if v is not None and v > 0 else None

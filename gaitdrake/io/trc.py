"""OpenSim TRC marker files in and out.

Layout (tab-separated): a PathFileType line; a line of header keys (DataRate CameraRate NumFrames
NumMarkers Units OrigDataRate OrigDataStartFrame OrigNumFrames) and one of their values; the
marker names (each followed by two empty fields); X1 Y1 Z1 X2 ...; an optional blank line; then
one row per frame: frame number, time (s), x y z per marker. Blank fields are gaps.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from gaitdrake.errors import DataError
from gaitdrake.io.c3d import LENGTH_UNITS, output_units
from gaitdrake.io.lab import LabRecording, blank_gaps
from gaitdrake.io.records import Trial


def read_trc(path: str | Path) -> LabRecording:
    """Read a TRC file -> LabRecording (metres, the file's axes, gaps NaN)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    try:
        lines = path.read_text(encoding="utf-8", errors="strict").splitlines()
    except UnicodeDecodeError:
        raise DataError(f"{path}: not a text TRC file (undecodable bytes)") from None
    if len(lines) < 5 or not lines[0].startswith("PathFileType"):
        raise DataError(f"{path}: not a TRC file (first line must start with 'PathFileType')")
    notes: list[str] = []
    header = dict(zip((k.strip() for k in lines[1].split("\t")), (v.strip() for v in lines[2].split("\t"))))
    rate, units = _header_rate_units(path, header, notes)
    names = _marker_names(path, lines[3], header, notes)
    data = _rows(path, lines, names)
    n_declared = _int_or(header.get("NumFrames"), len(data))
    if n_declared != len(data):
        notes.append(f"TRC header NumFrames {n_declared} but {len(data)} data rows: rows used")
    t0 = check_time_column(path, data[:, 1], rate, notes)
    xyz = data[:, 2:].reshape(len(data), len(names), 3) * LENGTH_UNITS[units]
    blank_gaps(xyz)
    return LabRecording(labels=tuple(names), channel_kind=(None,) * len(names), p_LM=xyz,
                        rate_hz=rate, units_in_file=units, source=str(path), notes=tuple(notes),
                        format="trc", start_time_s=t0)


def _header_rate_units(path: Path, header: dict, notes: list[str]) -> tuple[float, str]:
    try:
        rate = float(header["DataRate"])
    except (KeyError, ValueError):
        raise DataError(f"{path}: header field DataRate missing or not a number "
                        f"({header.get('DataRate')!r})") from None
    if not rate > 0:
        raise DataError(f"{path}: header field DataRate is {rate} (must be positive)")
    cam = header.get("CameraRate", "")
    if _is_float(cam) and float(cam) > 0 and abs(float(cam) - rate) > 1e-6 * rate:
        notes.append(f"TRC CameraRate {float(cam):g} Hz differs from DataRate {rate:g} Hz: "
                     "DataRate used")
    units_raw = header.get("Units", "")
    if units_raw.lower() not in LENGTH_UNITS:
        raise DataError(f"{path}: header field Units {units_raw!r} is not a length unit "
                        f"({', '.join(LENGTH_UNITS)})")
    return rate, units_raw.lower()


def _int_or(text, default: int) -> int:
    try:
        return int(float(text))
    except (TypeError, ValueError):
        return default


def _marker_names(path: Path, line: str, header: dict, notes: list[str]) -> list[str]:
    names_row = line.split("\t")
    if len(names_row) < 3 or names_row[0].strip() != "Frame#":
        raise DataError(f"{path}: line 4 must start with 'Frame#\tTime' and list the marker names")
    names = [n.strip() for n in names_row[2:] if n.strip()]
    if not names:
        raise DataError(f"{path}: line 4 lists no marker names")
    declared = _int_or(header.get("NumMarkers"), len(names))
    if declared != len(names):
        notes.append(f"TRC header NumMarkers {declared} but {len(names)} names listed: names used")
    return names


def _rows(path: Path, lines: list[str], names: list[str]) -> np.ndarray:
    """Data rows from line 6 on -> [T, 2 + 3 M] (Frame#, Time, x y z ...), blank fields NaN."""
    rows = []
    width = 2 + 3 * len(names)
    for ln, line in enumerate(lines[5:], start=6):
        if not line.strip():
            continue
        fields = line.split("\t")
        if len(fields) > width and any(f.strip() for f in fields[width:]):
            raise DataError(f"{path}: line {ln} has {len(fields)} fields, expected {width}")
        fields = (fields + [""] * width)[:width]  # trailing empty gap fields are often cut
        try:
            rows.append([float(f) if f.strip() else np.nan for f in fields])
        except ValueError:
            bad = next(i for i, f in enumerate(fields) if f.strip() and not _is_float(f))
            what = "Frame#" if bad == 0 else "Time" if bad == 1 else \
                f"{names[(bad - 2) // 3]} {'XYZ'[(bad - 2) % 3]}"
            raise DataError(f"{path}: line {ln}, field {what}: {fields[bad]!r} is not a number") from None
    if not rows:
        raise DataError(f"{path}: zero frames")
    return np.asarray(rows)


def time_quantum(t: np.ndarray) -> float:
    """The coarsest decimal step (1, 0.1, ..., 1e-9 s) all times are multiples of: the rounding
    of the Time column (OpenSim writes 3 decimals)."""
    for d in range(10):
        q = 10.0 ** -d
        if np.all(np.abs(t / q - np.round(t / q)) < 1e-6):
            return q
    return 0.0


def check_time_column(path: Path, t: np.ndarray, rate: float, notes: list[str]) -> float:
    """The Time column must be t0 + k / DataRate up to its rounding; -> t0 (s). A column rounded
    coarser than 1e-6 s (OpenSim: 3 decimals) is accepted when every time is within half its
    rounding step of the DataRate grid, with a note; anything else is a DataError."""
    if len(t) < 2 or not np.isfinite(t).all():
        return float(t[0]) if len(t) and np.isfinite(t[0]) else 0.0
    q = time_quantum(t)
    grid = t[0] + np.arange(len(t)) / rate
    dev = float(np.max(np.abs(t - grid)))
    if dev <= 0.5 * q + 1e-6 * max(1.0, abs(t[-1])) + 1e-9:
        if q > 1e-6 and dev > 1e-6:
            notes.append(f"TRC Time column rounded to {q:g} s (as OpenSim writes it): DataRate "
                         f"{rate:g} Hz agrees within the rounding (largest deviation {dev:.4f} s); "
                         "frame times taken as t0 + k / DataRate")
        return float(t[0])
    step = float(np.median(np.diff(t)))
    raise DataError(f"{path}: header field DataRate {rate:g} Hz is inconsistent with the Time "
                    f"column (median step {step:.6g} s = {(1.0 / step if step > 0 else float('nan')):.6g}"
                    f" Hz; times up to {dev:.4g} s off the DataRate grid)")


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def write_trc(path: str | Path, trial: Trial, *, units: str = "mm") -> Path:
    """Write `trial` (model frame) as a TRC file in `units` ("mm" or "m"); gaps are blank fields."""
    path = Path(path)
    k, valid = output_units(path, ".trc", units, trial)
    T, M = trial.mask.shape
    rate = trial.rate_hz
    out = [f"PathFileType\t4\t(X/Y/Z)\t{path.name}",
           "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\t"
           "OrigDataStartFrame\tOrigNumFrames",
           f"{rate:.6g}\t{rate:.6g}\t{T}\t{M}\t{units}\t{rate:.6g}\t1\t{T}",
           "Frame#\tTime\t" + "\t".join(f"{n}\t\t" for n in trial.marker_names).rstrip("\t"),
           "\t\t" + "\t".join(f"X{i + 1}\tY{i + 1}\tZ{i + 1}" for i in range(M)),
           ""]
    fmt = "{:.6f}" if units == "mm" else "{:.9f}"
    for f in range(T):
        cells = [str(f + 1), f"{f / rate:.9g}"]
        for m in range(M):
            if valid[f, m]:
                cells += [fmt.format(v * k) for v in trial.p_WM[f, m]]
            else:
                cells += ["", "", ""]
        out.append("\t".join(cells))
    path.write_text("\n".join(out) + "\n")
    return path

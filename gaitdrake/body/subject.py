"""subject.toml: a calibrated subject on disk (written by `gaitdrake calibrate`).

    [subject]
    height_m = 1.505           # m
    mass_kg = 47.5             # kg
    protocol = "Vicon Plug-in-Gait (lower or full body)"
    sources = ["PiG_Calibration-FlatFoot-Full.c3d"]   # informational
    [scales]                   # segment scale factors relative to the height-scaled model
    pelvis_width = 1.02        # (gaitdrake.body.segments.SCALE_NAMES, each within SCALE_BOUNDS)
    [offsets_m]                # marker offsets (m) in the marker's body frame
    LASI = [0.001, -0.002, 0.0]

`read_subject(path)` returns the `Subject` that `skeleton.load` builds the calibrated plant from.
"""
from __future__ import annotations

import math
from pathlib import Path

from gaitdrake.body.skeleton import Subject
from gaitdrake.errors import DataError
from gaitdrake.io.tomlfile import read_toml


def _number(x: float) -> str:
    return repr(float(x))


def _string(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def subject_toml(subject: Subject, protocol: str = "", sources=()) -> str:
    """The subject.toml text of `subject` (see the module docstring)."""
    lines = ["[subject]", f"height_m = {_number(subject.height_m)}",
             f"mass_kg = {_number(subject.mass_kg)}", f"protocol = {_string(protocol)}",
             "sources = [" + ", ".join(_string(str(s)) for s in sources) + "]", "", "[scales]"]
    lines += [f"{k} = {_number(v)}" for k, v in subject.segment_scales]
    lines += ["", "[offsets_m]"]
    lines += [f"{m[0]} = [{', '.join(_number(v) for v in m[1:])}]" for m in subject.marker_offsets]
    return "\n".join(lines) + "\n"


def write_subject(path: str | Path, subject: Subject, protocol: str = "", sources=()) -> None:
    Path(path).write_text(subject_toml(subject, protocol, sources))


def _table(doc: dict, name: str, path: Path) -> dict:
    t = doc.get(name, {})
    if not isinstance(t, dict):
        raise DataError(f"{path}: [{name}] must be a table")
    return t


def _finite(v, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise DataError(f"{where} must be a finite number, got {v!r}")
    return float(v)


def read_subject(path: str | Path) -> tuple[Subject, dict]:
    """subject.toml -> (Subject, {"protocol": str, "sources": [str]}). DataError (one line
    naming the file and field) on a missing file, bad TOML, unknown or out-of-range values."""
    path = Path(path)
    doc = read_toml(path, "subject file")
    head = _table(doc, "subject", path)
    for key in ("height_m", "mass_kg"):
        if key not in head:
            raise DataError(f"{path}: [subject] {key} is missing")
    height = _finite(head["height_m"], f"{path}: [subject] height_m")
    mass = _finite(head["mass_kg"], f"{path}: [subject] mass_kg")
    scales = tuple((k, _finite(v, f"{path}: [scales] {k}"))
                   for k, v in _table(doc, "scales", path).items())
    offsets = []
    for m, d in _table(doc, "offsets_m", path).items():
        if not isinstance(d, list) or len(d) != 3:
            raise DataError(f"{path}: [offsets_m] {m} must be a list of 3 numbers (m)")
        offsets.append((m, *(_finite(v, f"{path}: [offsets_m] {m}") for v in d)))
    try:
        subject = Subject(height, mass, segment_scales=scales, marker_offsets=tuple(offsets))
    except ValueError as e:
        raise DataError(f"{path}: {e}") from None
    return subject, {"protocol": str(head.get("protocol", "")),
                     "sources": [str(s) for s in head.get("sources", [])]}

"""Lencioni et al. 2019 (Sci. Data 6:309) `SubjectN.mat` files: every Walking trial.

Expected layout (from public third-party loaders, not from the authors' files, hence the tolerance):
a struct `s` with `s.Data(k)` trials holding `.Task` ('Walking', 'ToeWalking', ...), `.Marker`
(3 M x N: x y z rows per marker), `.Foot` (the side whose stride the trial is), `.cadence`; the marker
names in `s.MarkerVarName` (or in each trial); the kinematic rate in `s.KinFreq` (Hz).
Each field is looked up by its documented name first, then case-insensitively; a missing one is a
DataError naming it and listing the fields that are there.

Marker names follow the LAMB protocol (29 markers). `lamb_mapping` maps what has a Plug-in-Gait
counterpart, recognising the side as a prefix or suffix (L/R, LX/RX, SX/DX = sinistra/destra):
ASIS (SIAS) -> ?ASI, PSIS (SIPS) -> ?PSI, thigh -> ?THI, lateral femoral epicondyle (LE, FLE, KNEE)
-> ?KNE, shank/tibia -> ?TIB, lateral malleolus (LM, MAL) -> ?ANK, heel/calcaneus -> ?HEE,
2nd metatarsal head / toe -> ?TOE, C7, T10, jugular notch (IJ, JN) -> CLAV, xiphoid (PX) -> STRN.
Approximation, reported in the notes when used: the 5th metatarsal head (MT5, VMH) stands in for
?TOE when no toe/2nd-metatarsal marker exists (about 3-4 cm lateral of Plug-in-Gait's TOE).
Anything else (trochanter, fibular head, acromion, ...) is dropped and listed in the notes.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from scipy.io import loadmat

from gaitdrake.errors import DataError
from gaitdrake.io.c3d import LENGTH_UNITS, height_to_m
from gaitdrake.io.lab import LabRecording, blank_gaps
from gaitdrake.io.records import GaitEvent

_SIDED = {
    "ASI": ("ASIS", "ASI", "SIAS", "IAS", "AIS"),
    "PSI": ("PSIS", "PSI", "SIPS", "IPS", "PIS"),
    "THI": ("THI", "THIGH", "TH", "WAND"),
    "KNE": ("KNE", "KNEE", "LE", "FLE", "EPI", "LEP", "LFE", "LFC", "EL"),
    "TIB": ("TIB", "TIBIA", "SHANK", "SK", "SHA"),
    "ANK": ("ANK", "ANKLE", "LM", "MAL", "LMAL", "MALL", "LAM"),
    "HEE": ("HEE", "HEEL", "CAL", "CALC", "CA", "HL"),
    "TOE": ("TOE", "MT2", "MET2", "MH2", "IIMT", "M2"),
}
_SIDED_APPROX = {"TOE": ("MT5", "MET5", "VMT", "VMH", "MH5", "M5", "VM")}
_CENTRAL = {"C7": ("C7",), "T10": ("T10",), "CLAV": ("CLAV", "CLA", "IJ", "JN", "SJN"),
            "STRN": ("STRN", "STR", "PX", "XP", "XIPH", "SXS")}
_SIDE_WORDS = {"L": "L", "LEFT": "L", "LX": "L", "SX": "L", "R": "R", "RIGHT": "R", "RX": "R", "DX": "R"}


def _landmark(label: str) -> tuple[str | None, str]:
    """'ASIS_RX' / 'R_ASIS' / 'RASIS' -> ('R', 'ASIS'); 'C7' -> (None, 'C7')."""
    t = label.strip().upper()
    parts = [p for p in re.split(r"[\s_.\-:]+", t) if p]
    if len(parts) >= 2:
        if parts[-1] in _SIDE_WORDS:
            return _SIDE_WORDS[parts[-1]], "".join(parts[:-1])
        if parts[0] in _SIDE_WORDS:
            return _SIDE_WORDS[parts[0]], "".join(parts[1:])
    t = "".join(parts)
    return None, t


def lamb_mapping(labels) -> tuple[dict[str, list[str]], list[str]]:
    """File labels -> ({model marker: [file label]}, notes about approximations)."""
    exact: dict[str, str] = {}
    approx: dict[str, str] = {}
    for lab in labels:
        side, name = _landmark(lab)
        if side is None and name[:1] in ("L", "R") and len(name) > 2:
            # glued prefix ("RASIS"): accept only when the rest is a known landmark
            cand = name[1:]
            if any(cand in alts for alts in (*_SIDED.values(), *_SIDED_APPROX.values())):
                side, name = name[0], cand
        if side is None:
            for model, alts in _CENTRAL.items():
                if name in alts:
                    exact.setdefault(model, lab)
            continue
        for suffix, alts in _SIDED.items():
            if name in alts:
                exact.setdefault(side + suffix, lab)
        for suffix, alts in _SIDED_APPROX.items():
            if name in alts:
                approx.setdefault(side + suffix, lab)
    table = {m: [lab] for m, lab in exact.items()}
    notes = []
    for m, lab in approx.items():
        if m not in table:
            table[m] = [lab]
            notes.append(f"approximate mapping: {m} from {lab} (5th metatarsal head)")
    return table, notes


def _fields(obj) -> list[str]:
    return list(getattr(obj, "_fieldnames", []) or [])


def _get(obj, names, where: str, path: Path, required: bool = True):
    """Documented names first, then case-insensitive; DataError naming the field if required."""
    fields = _fields(obj)
    for n in names:
        if n in fields:
            return getattr(obj, n)
    low = {f.lower(): f for f in fields}
    for n in names:
        if n.lower() in low:
            return getattr(obj, low[n.lower()])
    if required:
        raise DataError(f"{path}: field {where}.{names[0]} missing (fields: {', '.join(fields) or 'none'})")
    return None


def _find_names(s, trial, path: Path):
    for obj in (trial, s):
        v = _get(obj, ("MarkerVarName", "MarkerNames", "MarkerLabels"), "s", path, required=False)
        if v is None:
            for f in _fields(obj):
                if "marker" in f.lower() and ("name" in f.lower() or "label" in f.lower()):
                    v = getattr(obj, f)
                    break
        if v is not None:
            return [str(x).strip() for x in np.atleast_1d(v)]
    raise DataError(f"{path}: field s.MarkerVarName missing (no field naming the markers in s or "
                    f"s.Data; fields of s: {', '.join(_fields(s))})")


def _number(v) -> float | None:
    try:
        x = float(np.ravel(v)[0])
    except (TypeError, ValueError, IndexError):
        return None
    return x if np.isfinite(x) and x > 0 else None


def _anthropometrics(s) -> tuple[float | None, float | None]:
    height = mass = None
    objs = [s] + [getattr(s, f) for f in _fields(s) if _fields(getattr(s, f))]
    for obj in objs:
        for f in _fields(obj):
            fl = f.lower()
            if height is None and ("height" in fl or "stature" in fl):
                height = _number(getattr(obj, f))
            if mass is None and ("mass" in fl or "weight" in fl):
                mass = _number(getattr(obj, f))
    if height is not None:
        height = height_to_m(height)
    return height, mass


def _load_struct(path: Path):
    """The struct `s` of a SubjectN.mat (or its only struct variable)."""
    try:
        mat = loadmat(str(path), squeeze_me=True, struct_as_record=False)
    except NotImplementedError:
        raise DataError(f"{path}: MATLAB v7.3 (HDF5) file; save it with -v7 to read it") from None
    except Exception as e:  # scipy raises ValueError/TypeError/MatReadError on corrupt files
        raise DataError(f"{path}: not a readable MATLAB .mat file ({e})") from None
    structs = {k: v for k, v in mat.items() if not k.startswith("__") and _fields(v)}
    if "s" in structs:
        return structs["s"]
    if len(structs) == 1:
        return next(iter(structs.values()))
    raise DataError(f"{path}: no struct variable 's' (variables: "
                    f"{', '.join(k for k in mat if not k.startswith('__')) or 'none'})")


def _marker_array(s, trial, where: str, path: Path, notes: list[str]):
    """-> (marker names [M], xyz [T, M, 3] (m, gaps NaN), units in the file)."""
    names = _find_names(s, trial, path)
    if len(names) and all(re.search(r"[_ ]?[XYZxyz]$", n) for n in names) and len(names) % 3 == 0 \
            and len({re.sub(r"[_ ]?[XYZxyz]$", "", n) for n in names}) == len(names) // 3:
        names = [re.sub(r"[_ ]?[XYZxyz]$", "", n) for n in names[::3]]  # per-coordinate names
    marker = np.asarray(_get(trial, ("Marker", "Markers"), where, path), dtype=float)
    M = len(names)
    if marker.ndim != 2 or 3 * M not in marker.shape:
        raise DataError(f"{path}: field {where}.Marker has shape {marker.shape}, expected "
                        f"{3 * M} x N rows (3 per name in MarkerVarName)")
    if marker.shape[0] != 3 * M:
        marker = marker.T
    T = marker.shape[1]
    if T == 0:
        raise DataError(f"{path}: field {where}.Marker has zero frames")
    xyz = marker.T.reshape(T, M, 3)
    units_v = _get(trial, ("MarkerUnit", "Units"), where, path, required=False)
    if units_v is not None and str(units_v).strip().lower() in LENGTH_UNITS:
        units = str(units_v).strip().lower()
    else:
        with np.errstate(invalid="ignore"):
            spread = np.nanmedian(np.nanmax(xyz, axis=1) - np.nanmin(xyz, axis=1)) \
                if np.isfinite(xyz).any() else 0.0
        units = "mm" if spread > 50 else "cm" if spread > 5 else "m"
        notes.append(f"units not stated in the file: {units} inferred from the marker spread")
    xyz = xyz * LENGTH_UNITS[units]
    blank_gaps(xyz)
    return names, xyz, units


def _trial_recording(s, trial, k: int, task: str, path: Path, height, mass) -> LabRecording:
    """One Walking trial s.Data(k) -> LabRecording."""
    where = f"s.Data({k + 1})"
    notes = [f"Lencioni trial {where}" + (f", task {task}" if task else ", no Task field: kept")]
    rate_v = _get(trial, ("KinFreq",), where, path, required=False)
    if rate_v is None:
        rate_v = _get(s, ("KinFreq", "FreqKin", "MarkerFreq"), "s", path)
    rate = _number(rate_v)
    if rate is None:
        raise DataError(f"{path}: field s.KinFreq is {rate_v!r}, not a positive rate (Hz)")
    names, xyz, units = _marker_array(s, trial, where, path, notes)
    T = xyz.shape[0]
    events = ()
    foot = _get(trial, ("Foot",), where, path, required=False)
    word = str(foot).strip().upper() if foot is not None else ""
    side = (_SIDE_WORDS.get(word) or _SIDE_WORDS.get(word[:1], "")).lower()
    if side in ("l", "r"):
        events = (GaitEvent(side, "foot_strike", 0.0), GaitEvent(side, "foot_strike", (T - 1) / rate))
        notes.append(f"events inferred from the layout: one stride of the {side} foot, strikes "
                     "at the first and last frames")
    cad = _number(_get(trial, ("cadence", "Cadence"), where, path, required=False))
    if cad is not None:
        notes.append(f"cadence in file: {cad:g}")
    table, map_notes = lamb_mapping(names)
    return LabRecording(labels=tuple(names), channel_kind=(None,) * len(names), p_LM=xyz,
                        rate_hz=rate, units_in_file=units, events=events, height_m=height,
                        mass_kg=mass, subject=path.stem, source=f"{path}#Data({k + 1})",
                        notes=tuple(notes + map_notes), format="lencioni-mat",
                        default_mapping=table or None)


def read_lencioni(path: str | Path) -> list[LabRecording]:
    """SubjectN.mat -> one LabRecording per Walking trial (metres, the file's axes)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    s = _load_struct(path)
    data = np.atleast_1d(_get(s, ("Data",), "s", path))
    height, mass = _anthropometrics(s)
    out, tasks = [], []
    for k, trial in enumerate(data):
        task = _get(trial, ("Task",), f"s.Data({k + 1})", path, required=False)
        task = str(task).strip() if task is not None else ""
        tasks.append(task or "?")
        if task and task.lower() != "walking":
            continue
        out.append(_trial_recording(s, trial, k, task, path, height, mass))
    if not out:
        raise DataError(f"{path}: no Walking trial in s.Data (tasks: {', '.join(tasks) or 'none'})")
    return out

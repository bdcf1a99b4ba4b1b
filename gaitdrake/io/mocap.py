"""Motion capture in: C3D, TRC and Lencioni .mat files -> `Trial` in the model frame.

The only place where units and lab axes are converted. A file reader (gaitdrake.io.c3d, .trc,
.lencioni) returns a `LabRecording` (metres, the file's lab axes, the file's labels); this module
then
1. maps file labels to the model's markers: the built-in protocol (Plug-in-Gait, ISB/CAST
   anatomical, OpenSim gait2392; gaitdrake.io.protocols) that maps the most measured markers, or
   a TOML table given by the user,
2. finds the vertical axis (trunk/pelvis minus feet) and the walking direction (pelvis travel;
   on a treadmill, opposite to the stance foot's motion) unless given, and rotates lab -> model
   (Z up, X forward, Y left, right-handed),
3. decides treadmill vs overground (pelvis progression < 0.25 m/s) and moves treadmill trials into
   the belt frame (x += v_belt t), with v_belt given or estimated from the stance foot,
4. brings force plates into the model frame as the force on the body (gaitdrake.io.plates); a
   TRC trial gets the ground reactions of an OpenSim .mot (given, or found beside it by OpenSim's
   naming) and the subject's mass from an OpenSim scale setup beside it,
and records all of it in `Trial.notes` (and, structured, in `inspect`).
"""
from __future__ import annotations

import contextlib
import dataclasses
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from gaitdrake import resources
from gaitdrake.errors import DataError, GaitdrakeError
from gaitdrake.io.c3d import read_c3d
from gaitdrake.io.lab import LabRecording
from gaitdrake.io.lencioni import read_lencioni
from gaitdrake.io.markers import MARKERS, PELVIS_MARKERS
from gaitdrake.io.mot import grf_beside, read_mot_plates, subject_beside
from gaitdrake.io.plates import to_model
from gaitdrake.io.protocols import (MarkerSelection, file_markers, load_protocol, recognise,
                                    select_markers)
from gaitdrake.io.records import Trial
from gaitdrake.io.sanity import mask_impossible
from gaitdrake.io.trc import read_trc

TREADMILL_MAX_PROGRESSION_M_S = 0.25  # slower pelvis progression than this: no overground walking
STATIC_MAX_BELT_M_S = 0.15  # ... and feet slower than this: a static trial, not a treadmill
AXIS_SNAP_DEG = 10.0  # directions this close to a lab axis are taken as that axis

_UPPER = ("C7", "T10", "CLAV", "STRN") + PELVIS_MARKERS
_LOWER = ("LANK", "RANK", "LHEE", "RHEE", "LTOE", "RTOE")
_FEET = {"l": ("LHEE", "LTOE", "LANK"), "r": ("RHEE", "RTOE", "RANK")}
SUPPORTED = (".c3d", ".trc", ".mat")


@dataclass(frozen=True)
class Conversion:
    """How a recording was brought into the model frame (for `inspect`).

    R_ML [3, 3]: p_model = R_ML p_lab (before the treadmill shift); vertical/forward: lab
    direction names ("+Z", "-Y" or a vector when not along an axis); belt_speed_m_s: None overground.
    protocol/protocol_title: the marker table used; sources {model marker: file label(s) or
    derivation}; derived: model markers computed from others; placement {model marker: how the
    model uses the protocol's landmark} where the table says; approximate: the markers mapped to
    a nearby landmark (placement gives the offset); static: a standing trial (no progression,
    no belt).
    """

    R_ML: np.ndarray
    vertical: str
    forward: str
    treadmill: bool
    belt_speed_m_s: float | None
    belt_speed_source: str | None
    units_in_file: str
    format: str
    missing_markers: tuple[str, ...]
    all_gap_markers: tuple[str, ...]
    extra_markers: tuple[str, ...]
    excluded_channels: dict = field(default_factory=dict)
    protocol: str = ""
    protocol_title: str = ""
    sources: dict = field(default_factory=dict)
    derived: tuple[str, ...] = ()
    placement: dict = field(default_factory=dict)
    static: bool = False
    approximate: tuple[str, ...] = ()


# ----------------------------------------------------------------------------- mapping


def default_mapping() -> dict[str, list[str]]:
    """Plug-in-Gait: {model marker: [file label, ...]} from gaitdrake/resources/pig_mapping.toml."""
    return load_mapping(resources.path("pig_mapping.toml"))


def load_mapping(mapping: dict | str | Path) -> dict[str, list[str]]:
    """A mapping {model marker: [file label or "midpoint(A, B)", ...]} from a dict or a TOML file
    (format: gaitdrake/resources/pig_mapping.toml). Keys must be model markers (MARKERS);
    matching of file labels ignores case, subject prefixes ("Name:LASI") and separators."""
    return {k: list(v) for k, v in load_protocol(mapping).markers.items()}


# ----------------------------------------------------------------------------- frames

_AXIS_NAMES = "XYZ"


def parse_direction(s: str, what: str) -> np.ndarray:
    """'+Z', '-y', 'x' -> unit lab vector [3]."""
    t = s.strip().upper()
    sign = -1.0 if t.startswith("-") else 1.0
    t = t.lstrip("+-")
    if t not in ("X", "Y", "Z"):
        raise DataError(f"{what} must be one of +X -X +Y -Y +Z -Z, not {s!r}")
    v = np.zeros(3)
    v[_AXIS_NAMES.index(t)] = sign
    return v


def direction_name(v: np.ndarray) -> str:
    """A unit vector -> '+X'-style name when along an axis, else '[0.71, 0.71, 0]'."""
    i = int(np.argmax(np.abs(v)))
    if abs(abs(v[i]) - 1.0) < 1e-9:
        return ("+" if v[i] > 0 else "-") + _AXIS_NAMES[i]
    return "[" + ", ".join(f"{x:.3f}" for x in v) + "]"


def _snap(v: np.ndarray) -> np.ndarray:
    """Round a unit vector to the nearest lab axis when within AXIS_SNAP_DEG."""
    i = int(np.argmax(np.abs(v)))
    if abs(v[i]) >= np.cos(np.radians(AXIS_SNAP_DEG)):
        out = np.zeros(3)
        out[i] = np.sign(v[i])
        return out
    return v / np.linalg.norm(v)


def _mean_of(p: np.ndarray, names: Sequence[str], wanted: Sequence[str]) -> np.ndarray:
    """[T, 3] per-frame mean of the wanted markers present (NaN where none is valid)."""
    cols = [i for i, n in enumerate(names) if n in wanted]
    if not cols:
        return np.full((p.shape[0], 3), np.nan)
    with _quiet():
        return np.nanmean(p[:, cols], axis=1)


@contextlib.contextmanager
def _quiet():
    """Silence numpy's 'mean of empty slice' RuntimeWarning: all-NaN frames are expected."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


def detect_vertical(p: np.ndarray, names: Sequence[str]) -> np.ndarray | None:
    """Lab up [3]: the axis of largest mean trunk/pelvis-minus-foot separation (None if unknown)."""
    up = _mean_of(p, names, _UPPER)
    low = _mean_of(p, names, _LOWER)
    with _quiet():
        sep = np.nanmean(up - low, axis=0)
    if not np.isfinite(sep).all() or np.abs(sep).max() < 0.2:
        return None
    i = int(np.argmax(np.abs(sep)))
    v = np.zeros(3)
    v[i] = np.sign(sep[i])
    return v


def _horizontal(v: np.ndarray, up: np.ndarray) -> np.ndarray:
    return v - np.outer(v @ up, up) if v.ndim == 2 else v - (v @ up) * up


def _velocity(x: np.ndarray, rate: float, half_window_s: float = 0.03) -> np.ndarray:
    """[T, 3] -> [T, 3] central difference over +-half_window (m/s); NaN where undefined."""
    k = max(1, int(round(half_window_s * rate)))
    v = np.full_like(x, np.nan)
    if x.shape[0] > 2 * k:
        v[k:-k] = (x[2 * k:] - x[:-2 * k]) * rate / (2 * k)
    return v


def pelvis_progression(p: np.ndarray, names, up: np.ndarray, rate: float):
    """-> (horizontal travel [3] (m) first->last valid pelvis frame, average speed (m/s))."""
    pel = _mean_of(p, names, PELVIS_MARKERS)
    if not np.isfinite(pel).all(axis=1).any():
        with _quiet():
            pel = np.nanmean(p, axis=1)  # no pelvis marker: the centroid of what there is
    ok = np.flatnonzero(np.isfinite(pel).all(axis=1))
    if len(ok) < 2:
        return np.zeros(3), 0.0
    d = _horizontal(pel[ok[-1]] - pel[ok[0]], up)
    return d, float(np.linalg.norm(d) / ((ok[-1] - ok[0]) / rate))


def stance_velocity(p: np.ndarray, names, axis: np.ndarray, rate: float) -> float:
    """Velocity (m/s, lab) along `axis` [3] at which the feet's markers dwell: the mode of the heel,
    toe and ankle velocities. On a treadmill a stance foot moves with the belt; each of its markers
    rides the belt for a third to a half of the cycle (heel early, toe late in stance) while swing
    and roll-over velocities spread out, so the densest velocity is the belt's (NaN if no feet)."""
    vals = []
    for m in (*_FEET["l"], *_FEET["r"]):
        if m in names:
            v = _velocity(p[:, list(names).index(m)], rate) @ axis
            vals.append(v[np.isfinite(v)])
    v = np.concatenate(vals) if vals else np.empty(0)
    if len(v) < 10:
        return float("nan")
    lo, hi = np.percentile(v, [1, 99])
    edges = np.arange(lo - 0.1, hi + 0.11, 0.01)
    hist, _ = np.histogram(v, bins=edges)
    kernel = np.exp(-0.5 * (np.arange(-6, 7) / 3.0) ** 2)  # 0.03 m/s Gaussian smoothing
    peak = edges[np.argmax(np.convolve(hist, kernel, mode="same"))] + 0.005
    near = v[np.abs(v - peak) < 0.05]
    return float(np.median(near)) if len(near) else float(peak)


def walking_axis_from_feet(p: np.ndarray, names, up: np.ndarray) -> np.ndarray | None:
    """Horizontal principal direction of foot excursion [3] (sign arbitrary), None if no feet."""
    rows = []
    for side in ("l", "r"):
        f = _mean_of(p, names, _FEET[side])
        f = f[np.isfinite(f).all(axis=1)]
        if len(f) > 2:
            rows.append(_horizontal(f - f.mean(axis=0), up))
    if not rows:
        return None
    X = np.concatenate(rows)
    _, _, vt = np.linalg.svd(X, full_matrices=False)
    return vt[0]


def rotation_lab_to_model(up: np.ndarray, forward: np.ndarray) -> np.ndarray:
    """R_ML [3, 3] (rows: model X, Y, Z in lab coordinates), right-handed, Y = Z x X."""
    z = up / np.linalg.norm(up)
    x = _horizontal(forward, z)
    n = np.linalg.norm(x)
    if n < 1e-6:
        raise DataError("the walking direction is parallel to the vertical axis")
    x = x / n
    return np.stack([x, np.cross(z, x), z])


# ----------------------------------------------------------------------------- conversion


def select(rec: LabRecording, mapping=None) -> MarkerSelection:
    """The recording's model markers: a user mapping (dict or TOML file), else the reader's own
    table (Lencioni: LAMB), else the built-in protocol that fits best."""
    kinds, src = rec.channel_kind, rec.source
    if mapping is not None:
        proto = load_protocol(mapping)
    elif rec.default_mapping is not None:
        proto = load_protocol(rec.default_mapping, "lamb" if rec.format == "lencioni-mat" else "reader")
    else:
        return recognise(rec.labels, kinds, rec.p_LM, src)
    sel = select_markers(rec.labels, kinds, rec.p_LM, proto, src)
    if not sel.names:
        raise DataError(f"{src}: no marker maps to the model's markers ({' '.join(MARKERS)}) with "
                        f"the mapping {proto.source}; file markers: {file_markers(rec.labels, kinds)}")
    return sel


def _marker_notes(rec: LabRecording, sel: MarkerSelection, notes: list[str]) -> dict[str, int]:
    """Notes on the protocol, the excluded channels and the unused markers; -> excluded counts."""
    proto = sel.protocol
    approx = sel.approximate
    notes.append(f"marker protocol: {proto.title} ({len(sel.names)} model markers"
                 + (f"; {len(sel.derived)} derived: {' '.join(sel.derived)}" if sel.derived else "")
                 + (f"; near, not at, the Plug-in-Gait place: {' '.join(approx)}" if approx else "")
                 + ")")
    notes.extend(sel.notes)
    excluded: dict[str, int] = {}
    for k in rec.channel_kind:
        if k is not None:
            excluded[k] = excluded.get(k, 0) + 1
    if excluded:
        notes.append("excluded non-marker POINT channels: "
                     + ", ".join(f"{n} {k}" for k, n in sorted(excluded.items())))
    if sel.unused:
        notes.append(f"dropped {len(sel.unused)} marker(s) the model does not use: "
                     f"{' '.join(sel.unused)}")
    return excluded


def _check_required(src: str, required: Sequence[str], missing, all_gap) -> None:
    unknown_required = [m for m in required if m not in MARKERS]
    if unknown_required:
        raise DataError(f"{src}: required marker(s) {' '.join(unknown_required)} are not model markers")
    bad_required = [m for m in required if m in missing or m in all_gap]
    if bad_required:
        unmeasured = [m for m in bad_required if m in all_gap]
        raise DataError(f"{src}: required marker(s) missing: {' '.join(bad_required)}"
                        + (f" (present but never measured: {' '.join(unmeasured)})"
                           if unmeasured else ""))


def to_trial(rec: LabRecording, *, mapping=None, vertical: str | None = None,
             forward: str | None = None, belt_speed: float | None = None,
             treadmill: bool | None = None, required: Sequence[str] = ()) -> tuple[Trial, Conversion]:
    """LabRecording -> (Trial in the model frame, Conversion); see the module docstring."""
    src = rec.source
    notes = list(rec.notes)
    if rec.p_LM.shape[0] == 0:
        raise DataError(f"{src}: zero frames")
    sel = select(rec, mapping)
    excluded = _marker_notes(rec, sel, notes)
    names = list(sel.names)
    p = sel.p.copy()
    notes += mask_impossible(p, rec.rate_hz, names)  # impossible samples -> gaps
    valid = np.isfinite(p).all(axis=2)
    p[~valid] = np.nan
    missing = [m for m in MARKERS if m not in names]
    all_gap = [m for i, m in enumerate(names) if not valid[:, i].any()]
    _check_required(src, required, missing, all_gap)
    if missing:
        notes.append(f"model markers not in the file: {' '.join(missing)}")
    if all_gap:
        notes.append(f"marker(s) with no valid frame (kept, fully masked): {' '.join(all_gap)}")
    gaps = [(m, int((~valid[:, i]).sum())) for i, m in enumerate(names) if (~valid[:, i]).any()]
    if gaps:
        notes.append("masked frames per marker: " + ", ".join(f"{m} {n}" for m, n in gaps))

    rate = rec.rate_hz
    R, belt, belt_src, static = _frame(p, names, rate, src, notes, vertical=vertical, forward=forward,
                               belt_speed=belt_speed, treadmill=treadmill)
    q = p @ R.T
    units = rec.units_in_file
    notes.append("units: m in the file, no conversion" if units == "m" else f"units: {units} -> m")
    if belt is not None:
        q[..., 0] += belt * (np.arange(q.shape[0]) / rate)[:, None]
        notes.append(f"treadmill: belt frame, x += {belt:.3f} m/s * t (belt speed {belt_src})")
    plates = None if rec.plates is None else to_model(rec.plates, R, belt, rec.mass_kg, notes)
    trial = Trial(marker_names=tuple(names), p_WM=q, mask=valid, rate_hz=rate,
                  interpolated=np.zeros_like(valid), height_m=rec.height_m, mass_kg=rec.mass_kg,
                  subject=rec.subject, events=tuple(rec.events), force_plates=plates, source=src,
                  notes=tuple(notes))
    proto = sel.protocol
    conv = Conversion(R_ML=R, vertical=direction_name(R[2]), forward=direction_name(R[0]),
                      treadmill=belt is not None, belt_speed_m_s=belt, belt_speed_source=belt_src,
                      units_in_file=units, format=rec.format, missing_markers=tuple(missing),
                      all_gap_markers=tuple(all_gap), extra_markers=tuple(sel.unused),
                      excluded_channels=excluded, protocol=proto.name, protocol_title=proto.title,
                      sources=dict(sel.sources), derived=sel.derived,
                      placement={m: v for m, v in proto.placement.items()}, static=static,
                      approximate=sel.approximate)
    return trial, conv


def _frame(p, names, rate, src, notes, *, vertical, forward, belt_speed, treadmill):
    """Lab -> model rotation and treadmill decision for p [T, M, 3] (m, lab); appends to notes.

    -> (R_ML [3, 3], belt speed (m/s) or None when overground/static, "given"/"estimated"/None,
    static: neither the pelvis nor the stance foot moves).
    """
    up = parse_direction(vertical, "vertical") if vertical else detect_vertical(p, names)
    if up is None:
        up = np.array([0.0, 0.0, 1.0])
        notes.append("vertical axis not detectable (no trunk/pelvis and foot markers): assumed +Z")
    else:
        notes.append(f"vertical axis: lab {direction_name(up)} ({'given' if vertical else 'detected'})")
    travel, speed = pelvis_progression(p, names, up, rate)
    if belt_speed is not None:
        if not (np.isfinite(belt_speed) and 0.0 < belt_speed < 10.0):
            raise DataError(f"{src}: belt speed {belt_speed} m/s must be in (0, 10)")
        if treadmill is None:
            treadmill = True
    fwd_given = parse_direction(forward, "forward") if forward else None
    if fwd_given is not None and abs(fwd_given @ up) > 0.5:
        raise DataError(f"{src}: forward {forward} is the vertical axis {direction_name(up)}")
    is_treadmill = treadmill if treadmill is not None else speed < TREADMILL_MAX_PROGRESSION_M_S
    belt, belt_src, static = None, None, False
    if is_treadmill:
        if fwd_given is not None:
            fwd = fwd_given
        else:
            axis = walking_axis_from_feet(p, names, up)
            if axis is None:
                raise DataError(f"{src}: treadmill trial without foot markers: give --forward")
            axis = _snap(axis)
            m = stance_velocity(p, names, axis, rate)
            fwd = -np.sign(m) * axis if np.isfinite(m) and m != 0 else axis
        est = -stance_velocity(p, names, _horizontal(fwd, up), rate)
        est = 0.0 if not np.isfinite(est) else est
        if belt_speed is not None:
            belt, belt_src = float(belt_speed), "given"
        elif treadmill is None and abs(est) < STATIC_MAX_BELT_M_S:
            # neither the pelvis nor the stance foot moves: a static trial, not a treadmill
            static = True
            notes.append(f"pelvis progression {speed:.2f} m/s and stance-foot speed {abs(est):.2f} "
                         "m/s: static trial, no treadmill conversion")
        else:
            belt, belt_src = est, "estimated"
    else:
        if fwd_given is not None:
            fwd = fwd_given
        elif np.linalg.norm(travel) > 1e-6:
            fwd = _snap(travel / np.linalg.norm(travel))
        else:
            fwd = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
            notes.append("no progression at all: forward axis arbitrary")
    R = rotation_lab_to_model(up, fwd)
    notes.append(f"walking direction: lab {direction_name(R[0])} "
                 f"({'given' if fwd_given is not None else 'detected'}); pelvis progression "
                 f"{speed:.2f} m/s")
    return R, belt, belt_src, static


def with_opensim_files(rec: LabRecording, path: Path, grf: str | Path | None) -> LabRecording:
    """A TRC recording plus its ground reactions (`grf`, else `<stem>_grf.mot` beside it) and,
    when the TRC has no mass, the subject from an OpenSim scale setup beside it."""
    notes = list(rec.notes)
    plates, mass, height = rec.plates, rec.mass_kg, rec.height_m
    mot = Path(grf) if grf is not None else grf_beside(path)
    if mot is not None:
        if grf is None:
            notes.append(f"{mot.name} found beside the TRC (OpenSim naming): ground reactions attached")
        plates = read_mot_plates(mot, rec.p_LM.shape[0], rec.rate_hz, rec.start_time_s, notes)
    if mass is None:
        found = subject_beside(path)
        if found is not None:
            mass, height = found[0], height if height is not None else found[1]
            notes.append(f"subject mass {mass:g} kg" + (f", height {height:g} m" if height else "")
                         + f" from {found[2].name} (OpenSim scale setup beside the TRC)")
    return dataclasses.replace(rec, plates=plates, mass_kg=mass, height_m=height, notes=tuple(notes))


def _recordings(path: Path, grf: str | Path | None = None) -> list[LabRecording]:
    ext = path.suffix.lower()
    if grf is not None and ext != ".trc":
        raise DataError(f"{path}: --grf (an OpenSim .mot) goes with a .trc file, not {ext or 'this file'}")
    if ext == ".c3d":
        return [read_c3d(path)]
    if ext == ".trc":
        return [with_opensim_files(read_trc(path), path, grf)]
    if ext == ".mat":
        return read_lencioni(path)
    raise DataError(f"{path}: unsupported file type {path.suffix or '(no extension)'!r} "
                    f"(supported: {' '.join(SUPPORTED)})")


def read_trial(path: str | Path, *, mapping: dict | str | Path | None = None,
               vertical: str | None = None, forward: str | None = None,
               belt_speed: float | None = None, treadmill: bool | None = None,
               required: Sequence[str] = (), grf: str | Path | None = None) -> Trial:
    """Read one .c3d or .trc file -> Trial (m, model frame, model markers only; see notes).

    mapping: {model marker: file label(s)} or a TOML file (default: the built-in protocol that
    fits); vertical/forward: lab directions like "+Y" (default: detected); belt_speed (m/s)
    implies a treadmill; treadmill: force the decision (default: pelvis progression < 0.25 m/s);
    required: model markers that must be present and measured (DataError listing all missing);
    grf: an OpenSim ground-reaction .mot for a .trc (default: `<stem>_grf.mot` beside it).
    """
    path = Path(path)
    if path.suffix.lower() not in (".c3d", ".trc"):
        raise DataError(f"{path}: read_trial reads one .c3d or .trc file "
                        f"(use read_trials for .mat files and directories)"
                        if path.suffix.lower() == ".mat" else
                        f"{path}: unsupported file type {path.suffix or '(no extension)'!r} "
                        f"(supported: {' '.join(SUPPORTED)})")
    rec = _recordings(path, grf)[0]
    return to_trial(rec, mapping=mapping, vertical=vertical, forward=forward,
                    belt_speed=belt_speed, treadmill=treadmill, required=required)[0]


def read_trials(path: str | Path, **kw) -> list[Trial]:
    """A file (.c3d/.trc -> [one Trial]; Lencioni SubjectN.mat -> every Walking trial) or a
    directory (every supported file in it, sorted by name). Keywords as for read_trial. The
    first unusable file raises DataError naming it (read_batch skips and reports instead)."""
    return [t for t, _ in convert_all(Path(path), **kw)]


def supported_files(directory: Path, suffixes: Sequence[str] = SUPPORTED) -> list[Path]:
    """The files of `directory` whose suffix is in `suffixes`, sorted by name (DataError if none)."""
    files = sorted(f for f in directory.iterdir() if f.suffix.lower() in suffixes and f.is_file())
    if not files:
        raise DataError(f"{directory}: no {'/'.join(suffixes)} files in this directory")
    return files


def convert_all(path: Path, grf: str | Path | None = None, **kw) -> list[tuple[Trial, Conversion]]:
    """(Trial, Conversion) for a file or every supported file of a directory; keywords as
    read_trial. The first unusable file raises DataError naming it."""
    if path.is_dir() and grf is not None:
        raise DataError(f"{path}: --grf goes with one .trc file, not a directory")
    return [to_trial(rec, **kw) for f in expand([path]) for rec in _recordings(f, grf)]


# ----------------------------------------------------------------------------- batches

# What makes one input of a batch unusable (reported and skipped); anything else is a bug and
# propagates.
BATCH_ERRORS = (GaitdrakeError, OSError, ValueError)


@dataclass
class Batch:
    """What a batch of inputs gave.

    pairs: (Trial, Conversion) of every usable recording, in input order (a directory's files
    sorted by name); skipped: (input, reason) of each unusable one, the reason without the
    input's name (input: a path, or a Lencioni recording "Subject.mat#...").
    """

    pairs: list = field(default_factory=list)
    skipped: list = field(default_factory=list)

    @property
    def trials(self) -> list[Trial]:
        return [t for t, _ in self.pairs]

    @property
    def total(self) -> int:
        """Inputs tried: the usable recordings and the skipped inputs."""
        return len(self.pairs) + len(self.skipped)


def expand(paths: Sequence[str | Path], suffixes: Sequence[str] = SUPPORTED,
           skipped: list | None = None) -> list[Path]:
    """Files of `paths` (each a file, kept whatever its suffix, or a directory: its files with a
    suffix in `suffixes`, sorted by name). A path that does not exist or a directory without
    such files is appended to `skipped` as (path, reason); DataError if `skipped` is None."""
    out: list[Path] = []
    for p in map(Path, paths):
        try:
            if p.is_dir():
                out += supported_files(p, suffixes)
            elif p.exists():
                out.append(p)
            else:
                raise DataError(f"{p}: no such file or directory")
        except DataError as e:
            if skipped is None:
                raise
            skipped.append((str(p), reason_of(e, p)))
    return out


def reason_of(error: BaseException, name) -> str:
    """The error's message without a leading "<name>: " (the batch line names the input)."""
    text = str(error).strip() or type(error).__name__
    text = text.splitlines()[0]
    for prefix in (f"{name}: ", f"{Path(str(name)).name}: "):
        if text.startswith(prefix):
            return text[len(prefix):]
    return text


def convert_batch(paths: Sequence[str | Path], grf: str | Path | None = None, **kw) -> Batch:
    """Every usable recording of `paths` (files and directories, see expand) -> Batch; an
    unusable file or recording (BATCH_ERRORS) is skipped with its reason. Keywords as read_trial."""
    batch = Batch()
    files = expand(paths, skipped=batch.skipped)
    if grf is not None and len(files) != 1:
        raise DataError(f"--grf goes with one .trc file, not {len(files)} files")
    for f in files:
        try:
            recs = _recordings(f, grf)
        except BATCH_ERRORS as e:
            batch.skipped.append((str(f), reason_of(e, f)))
            continue
        for rec in recs:
            try:
                batch.pairs.append(to_trial(rec, **kw))
            except BATCH_ERRORS as e:
                batch.skipped.append((rec.source or str(f), reason_of(e, rec.source or f)))
    return batch


def read_batch(paths: Sequence[str | Path], *, strict: bool = False, report: bool = True,
               **kw) -> Batch:
    """convert_batch(paths, **kw), then finish_batch: each skipped input reported on stderr,
    DataError when none is usable or (strict) any is not."""
    batch = convert_batch(paths, **kw)
    finish_batch(batch.skipped, batch.total, strict=strict, report=report)
    return batch


def finish_batch(skipped: Sequence[tuple[str, str]], total: int, *, strict: bool = False,
                 report: bool = True) -> None:
    """End a batch that skipped `skipped` [(input, reason)] of `total` inputs: check_usable,
    then (report) one line per skipped input on stderr ("gaitdrake: skipped INPUT: reason") and
    a summary line (how many, grouped by reason); then, when strict and some input was skipped,
    DataError."""
    check_usable(skipped, total)
    if not skipped:
        return
    why = skip_summary(skipped)
    if report:
        for name, reason in skipped:
            print(f"gaitdrake: skipped {name}: {reason}", file=sys.stderr)
        print(f"gaitdrake: skipped {len(skipped)} of {total} inputs ({why}); "
              f"went on with the other {total - len(skipped)}", file=sys.stderr)
    if strict:
        raise DataError(f"--strict: {len(skipped)} of {total} inputs unusable ({why})")


def check_usable(skipped: Sequence[tuple[str, str]], total: int) -> None:
    """DataError in one line when no input of the batch is usable (or there was none): the
    input's own message when there was one input, else the count by reason and the first."""
    if total == 0:
        raise DataError("no input given")
    if len(skipped) < total:
        return
    if len(skipped) == 1:
        raise DataError(f"{skipped[0][0]}: {skipped[0][1]}")
    raise DataError(f"none of the {len(skipped)} inputs is usable ({skip_summary(skipped)}); "
                    f"first: {skipped[0][0]}: {skipped[0][1]}")


def skip_summary(skipped: Sequence[tuple[str, str]]) -> str:
    """"2 truncated C3D, 1 not a readable C3D file": counts by the reason's first clause."""
    kinds: dict[str, int] = {}
    for _, reason in skipped:
        kind = reason.split(":")[0].split(" (")[0].strip()[:60] or "unreadable"
        kinds[kind] = kinds.get(kind, 0) + 1
    return ", ".join(f"{n} {k}" for k, n in sorted(kinds.items(), key=lambda kv: (-kv[1], kv[0])))

"""C3D in and out (ezc3d): markers, gaps, events, subject metadata and force platforms.

`read_c3d` returns a `LabRecording` in metres in the file's own lab axes; the lab -> model frame
rotation, the marker mapping and the treadmill conversion happen in gaitdrake.io.mocap, the EVENT
group is read by gaitdrake.io.events and the plates (types 1-4) decoded by gaitdrake.io.plates.
`write_c3d` writes a Trial (model frame) the way Vicon Nexus does: POINT:UNITS mm, labels with a
subject prefix, gaps as zeros with residual -1, an EVENT group, PROCESSING:Height/Bodymass, and
type-2 force platforms (z down) whose analog channels hold Fx Fy Fz (N) and Mx My Mz (N mm) of
the ground reaction on the subject about the sensor origin, in plate axes, as Nexus writes them.
Analog samples come from ezc3d already in physical units,
(raw - ANALOG:OFFSET) * ANALOG:SCALE * ANALOG:GEN_SCALE.
"""
from __future__ import annotations

import re
from pathlib import Path

import ezc3d
import numpy as np
from ezc3d import ezc3d as swig

from gaitdrake.errors import DataError
from gaitdrake.io.c3d_check import Header, check_c3d_header
from gaitdrake.io.events import read_events
from gaitdrake.io.lab import LabPlates, LabRecording, blank_gaps
from gaitdrake.io.plates import (CHANNELS, MIN_COP_FORCE_N, SUPPORTED_TYPES, decode_plate,
                                 orient_origin)
from gaitdrake.io.records import Trial

LENGTH_UNITS = {"mm": 1e-3, "cm": 1e-2, "dm": 1e-1, "m": 1.0, "in": 0.0254, "inch": 0.0254}


def output_units(path: Path, suffix: str, units: str, trial: Trial) -> tuple[float, np.ndarray]:
    """Check a writer's file name and units; return (file units per metre, valid [T, M] bool)."""
    if path.suffix.lower() != suffix:
        raise DataError(f"{path}: a {suffix[1:].upper()} file name must end in {suffix}")
    if units not in ("mm", "m"):
        raise DataError(f"{path}: units must be 'mm' or 'm', not {units!r}")
    return 1.0 / LENGTH_UNITS[units], trial.mask & np.isfinite(trial.p_WM).all(axis=2)

# Groups in which Vicon and other pipelines list model outputs stored as POINT channels.
_OUTPUT_GROUPS = {"ANGLES": "angles", "FORCES": "forces", "MOMENTS": "moments", "POWERS": "powers",
                  "SCALARS": "scalars", "REACTIONS": "forces"}
_OUTPUT_SUFFIXES = (("ANGLES", "angles"), ("ANGLE", "angles"), ("FORCES", "forces"),
                    ("FORCE", "forces"), ("MOMENTS", "moments"), ("MOMENT", "moments"),
                    ("POWERS", "powers"), ("POWER", "powers"))
# Plug-in-Gait segment origin/axis virtual points (PELO, LFEA, RTIL, ...), joint centres and CoM.
_VIRTUAL = re.compile(r"^(PEL|HED|TRX|[LR](FE|TI|FO|TO|CL|HU|RA|HN))[OALP]$|JC$|^CENTREOFMASS|^COM$"
                      r"|^CENTEROFMASS")


def strip_prefix(label: str) -> str:
    """'Subject:LASI' -> 'LASI' (Vicon subject prefixes); whitespace trimmed."""
    return label.strip().rsplit(":", 1)[-1].strip()


def classify_channel(label: str, output_labels: dict[str, str]) -> str | None:
    """The non-marker category of a POINT label ('angles', 'virtual', ...), or None for a marker.

    output_labels: {upper-case unprefixed label: category} from the POINT:ANGLES/... groups.
    """
    name = strip_prefix(label).upper()
    if not name or name.startswith("*"):
        return "unlabelled"
    if name in output_labels:
        return output_labels[name]
    for suffix, category in _OUTPUT_SUFFIXES:
        if name.endswith(suffix) and len(name) > len(suffix):
            return category
    if _VIRTUAL.search(name):
        return "virtual"
    return None


def _param(c, group: str, name: str, default=None):
    groups = c["parameters"]
    if group not in groups or name not in groups[group]:
        return default
    return groups[group][name]["value"]


def _strings(value) -> list[str]:
    if value is None:
        return []
    if isinstance(value, str):
        return [value]
    return [str(v).strip() for v in value]


def _add_int(c, group: str, name: str, values, description: str = "") -> None:
    """An INT parameter (ezc3d's add_parameter turns integer lists into FLOAT)."""
    a = np.asarray(values, dtype=np.int64)
    param = swig.Parameter(name, description)
    param.set(swig.VecInt([int(v) for v in a.reshape(-1, order="F")]), list(a.shape))
    c["parameters"].add_parameter(group, param)


def _header_frames(header: Header) -> int | None:
    """Frame count from the C3D header words 4-5 (first, last; 16-bit, 1-based) as the file holds
    them: ezc3d shortens its own header and POINT:FRAMES to what it could read."""
    first, last = header.frame_words
    if last == 65535 or last < first:  # saturated (> 65535 frames) or unset: unknown
        return None
    return last - first + 1


def _check_size(path: Path, c, header: Header) -> None:
    """A file cut inside its data block reads without complaint in ezc3d (it stops at EOF); compare
    the frame count the file's header announces, and the bytes that needs, with what is there."""
    got = np.asarray(c["data"]["points"]).shape[2]
    frames = _header_frames(header)
    if frames is None:
        return
    if frames > got:
        raise DataError(f"{path}: truncated C3D: the header announces {frames} frames, the file "
                        f"holds {got}")
    hdr = c["header"]
    start = _param(c, "POINT", "DATA_START")
    scale = _param(c, "POINT", "SCALE")
    if start is None or scale is None:
        return
    word = 4 if float(np.ravel(scale)[0]) < 0 else 2
    per_frame = 4 * hdr["points"]["size"] + hdr["analogs"]["size"] * _analog_ratio_header(c)
    need = (int(np.ravel(start)[0]) - 1) * 512 + frames * per_frame * word
    have = path.stat().st_size
    if have < need:
        raise DataError(f"{path}: truncated C3D: the header announces {frames} frames "
                        f"(data needs {need} bytes) but the file has {have} bytes")


def _analog_rate(path: Path, c, rate: float) -> float:
    """ANALOG:RATE (Hz), checked to be an integer multiple of the point rate (0 if no analogs)."""
    if c["header"]["analogs"]["size"] == 0:
        return 0.0
    arate_p = _param(c, "ANALOG", "RATE")
    arate = float(np.ravel(arate_p)[0]) if arate_p is not None and len(np.ravel(arate_p)) \
        else float(c["header"]["analogs"]["frame_rate"])
    ratio = arate / rate
    if ratio < 1 - 1e-9 or abs(ratio - round(ratio)) > 1e-6:
        raise DataError(f"{path}: ANALOG:RATE {arate:g} Hz is not an integer multiple of "
                        f"POINT:RATE {rate:g} Hz")
    return arate


def _analog_ratio_header(c) -> int:
    pr = c["header"]["points"]["frame_rate"]
    ar = c["header"]["analogs"]["frame_rate"]
    return int(round(ar / pr)) if pr > 0 else 0


def read_c3d(path: str | Path) -> LabRecording:
    """Read a C3D file into a LabRecording (lab axes, metres, gaps NaN; see module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    header, _ = check_c3d_header(path)  # header and parameters, before the C library sees them
    try:
        c = ezc3d.c3d(str(path))
    except Exception as e:  # ezc3d raises OSError/RuntimeError with its own wording
        raise DataError(f"{path}: not a readable C3D file ({e})") from None
    if np.asarray(c["data"]["points"]).ndim != 3 or np.asarray(c["data"]["points"]).shape[2] == 0:
        raise DataError(f"{path}: POINT data has zero frames")
    notes: list[str] = []
    rate = float(c["header"]["points"]["frame_rate"])
    rate_param = _param(c, "POINT", "RATE")
    if rate_param is not None and len(np.ravel(rate_param)):
        rate = float(np.ravel(rate_param)[0])
    if not rate > 0:
        raise DataError(f"{path}: POINT:RATE is {rate} Hz (must be positive)")
    _analog_rate(path, c, rate)  # before the size check: a bad ratio misleads ezc3d
    _check_size(path, c, header)
    units, k = _point_units(path, c, notes)
    labels, xyz = _points(path, c, k)
    output_labels = {}
    for group, category in _OUTPUT_GROUPS.items():
        for lab in _strings(_param(c, "POINT", group)):
            output_labels[strip_prefix(lab).upper()] = category
    channel_kind = tuple(classify_channel(lab, output_labels) for lab in labels)
    t0 = (_first_frame(c) - 1) / rate
    events = read_events(_param(c, "EVENT", "USED"), _param(c, "EVENT", "TIMES"),
                         _strings(_param(c, "EVENT", "CONTEXTS")),
                         _strings(_param(c, "EVENT", "LABELS")), t0, (xyz.shape[0] - 1) / rate, notes)
    height, mass = _subject_metadata(c, notes)
    plates = _read_plates(path, c, rate, xyz.shape[0], k, units, notes)
    return LabRecording(labels=tuple(labels), channel_kind=channel_kind, p_LM=xyz, rate_hz=rate,
                        units_in_file=units, events=events, plates=plates, height_m=height,
                        mass_kg=mass, subject=next(iter(_strings(_param(c, "SUBJECTS", "NAMES"))), ""),
                        source=str(path), notes=tuple(notes), format="c3d")


def _point_units(path: Path, c, notes: list[str]) -> tuple[str, float]:
    """POINT:UNITS -> (unit name, metres per unit); mm assumed (with a note) when missing."""
    units_raw = _strings(_param(c, "POINT", "UNITS"))
    units = units_raw[0].lower() if units_raw and units_raw[0] else ""
    if not units:
        units = "mm"
        notes.append("POINT:UNITS missing: assumed mm (the C3D default of Vicon and Qualisys)")
    if units not in LENGTH_UNITS:
        raise DataError(f"{path}: POINT:UNITS {units_raw[0]!r} is not a length unit "
                        f"({', '.join(LENGTH_UNITS)})")
    return units, LENGTH_UNITS[units]


def _points(path: Path, c, k: float) -> tuple[list[str], np.ndarray]:
    """-> (POINT labels, xyz [T, N, 3] (m) with gaps NaN: zeros, non-finite, negative residual)."""
    labels = _strings(_param(c, "POINT", "LABELS"))
    i = 2
    while _param(c, "POINT", f"LABELS{i}") is not None:  # >255 points continue in LABELS2, ...
        labels += _strings(_param(c, "POINT", f"LABELS{i}"))
        i += 1
    pts = np.asarray(c["data"]["points"], dtype=float)  # [4, N, T]
    labels = labels[: pts.shape[1]]
    if len(labels) < pts.shape[1]:
        raise DataError(f"{path}: POINT:LABELS lists {len(labels)} labels for {pts.shape[1]} points")
    xyz = np.transpose(pts[:3], (2, 1, 0)) * k  # [T, N, 3] m
    residual = np.asarray(c["data"]["meta_points"]["residuals"], dtype=float)
    blank_gaps(xyz)
    if residual.size:
        xyz[residual[0].T < 0] = np.nan  # a negative residual marks an invalid sample
    return labels, xyz


def _first_frame(c) -> int:
    """1-based capture frame of the trial's first frame (TRIAL:ACTUAL_START_FIELD, two 16-bit
    words, else the header)."""
    start_field = _param(c, "TRIAL", "ACTUAL_START_FIELD")
    if start_field is not None and len(np.ravel(start_field)) >= 1:
        words = [int(v) for v in np.ravel(start_field)]
        return words[0] + (65536 * words[1] if len(words) > 1 else 0)
    return int(c["header"]["points"]["first_frame"]) + 1


def _first_number(c, group: str, names) -> float | None:
    for n in names:
        v = _param(c, group, n)
        if v is not None and len(np.ravel(v)) and not isinstance(np.ravel(v)[0], str):
            x = float(np.ravel(v)[0])
            if x > 0:
                return x
    return None


def height_to_m(h: float) -> float:
    """Subject height stored in mm (Vicon), cm or m -> m."""
    return h / 1000.0 if h > 300 else h / 100.0 if h > 3 else h


def _subject_group(c) -> tuple[float | None, float | None]:
    """(height, mass) from a SUBJECT group of LABELS/UNITS/VALUES (e.g. 'weight' kg, 'height' m)."""
    labels = [s.lower() for s in _strings(_param(c, "SUBJECT", "LABELS"))]
    units = [s.lower() for s in _strings(_param(c, "SUBJECT", "UNITS"))]
    values = _param(c, "SUBJECT", "VALUES")
    values = [] if values is None else [float(v) for v in np.ravel(values)]
    height = mass = None
    for i, lab in enumerate(labels[: len(values)]):
        v, unit = values[i], units[i] if i < len(units) else ""
        if v > 0 and mass is None and lab in ("weight", "mass", "bodymass", "body mass"):
            mass = v * (0.45359237 if unit in ("lb", "lbs") else 1.0)
        if v > 0 and height is None and lab in ("height", "stature"):
            height = v * LENGTH_UNITS[unit] if unit in LENGTH_UNITS else height_to_m(v)
    return height, mass


def _subject_metadata(c, notes: list[str]) -> tuple[float | None, float | None]:
    """Subject height (m) and mass (kg): PROCESSING (Vicon: Height mm, Bodymass kg), else the
    SUBJECT group. C3D stores these as float32: round off the tails (86.69999694 kg -> 86.7)."""
    height = _first_number(c, "PROCESSING", ("Height", "HEIGHT", "height"))
    mass = _first_number(c, "PROCESSING", ("Bodymass", "BODYMASS", "Mass", "MASS", "Weight"))
    height = None if height is None else height_to_m(height)
    if height is None or mass is None:
        h2, m2 = _subject_group(c)
        if (mass is None and m2 is not None) or (height is None and h2 is not None):
            notes.append("subject height/mass from the SUBJECT group")
        height = height if height is not None else h2
        mass = mass if mass is not None else m2
    return (None if height is None else round(height, 5)), (None if mass is None else round(mass, 4))


def _moment_scale(unit: str, length_scale: float) -> tuple[float, bool]:
    """Analog moment unit string -> (factor to N m, recognised)."""
    u = re.sub(r"[\s.·*]", "", unit.lower())
    if u in ("nmm", "nmmm"):
        return 1e-3, True
    if u in ("nm",):
        return 1.0, True
    return length_scale, False  # Visual3D's rule: moments in N x POINT:UNITS


def _plate_geometry(path, c, n, k):
    """FORCE_PLATFORM TYPE, CORNERS [3, 4, P] (m), ORIGIN [3, P] (m), CHANNEL [rows, P], CAL_MATRIX."""
    types = [int(v) for v in np.ravel(_param(c, "FORCE_PLATFORM", "TYPE", []))]
    corners = _param(c, "FORCE_PLATFORM", "CORNERS")
    origin = _param(c, "FORCE_PLATFORM", "ORIGIN")
    channel = _param(c, "FORCE_PLATFORM", "CHANNEL")
    for name, v in (("TYPE", types if types else None), ("CORNERS", corners),
                    ("ORIGIN", origin), ("CHANNEL", channel)):
        if v is None or len(np.ravel(v)) == 0:
            raise DataError(f"{path}: FORCE_PLATFORM:USED is {n} but FORCE_PLATFORM:{name} is missing")
    corners = np.asarray(corners, dtype=float).reshape(3, 4, -1, order="F") * k
    origin = np.asarray(origin, dtype=float).reshape(3, -1, order="F") * k
    rows = channel.shape[0] if np.ndim(channel) == 2 else max(1, np.size(channel) // n)
    channel = np.asarray(channel, dtype=int).reshape(rows, -1, order="F")
    cal = _param(c, "FORCE_PLATFORM", "CAL_MATRIX")
    cal = None if cal is None or np.size(cal) == 0 else np.asarray(cal, dtype=float).reshape(6, 6, -1, order="F")
    if corners.shape[2] < n or origin.shape[1] < n or channel.shape[1] < n:
        raise DataError(f"{path}: FORCE_PLATFORM:CORNERS/ORIGIN/CHANNEL have fewer entries "
                        f"than FORCE_PLATFORM:USED={n}")
    return types, corners, origin, channel, cal


def _analog_block(path, c, rate, frames) -> tuple[np.ndarray, float]:
    """-> (analog [A, Ta] in physical units (ezc3d applies OFFSET, SCALE, GEN_SCALE), rate)."""
    analog = np.asarray(c["data"]["analogs"], dtype=float)  # [1, A, Ta]
    arate = _analog_rate(path, c, rate)
    ratio = int(round(arate / rate))
    if analog.shape[2] != frames * ratio:
        raise DataError(f"{path}: ANALOG data has {analog.shape[2]} samples, expected "
                        f"{frames} frames x {ratio} = {frames * ratio} at ANALOG:RATE {arate:g} Hz")
    return analog[0], arate


def _read_plates(path, c, rate, frames, k, units, notes) -> LabPlates | None:
    used = _param(c, "FORCE_PLATFORM", "USED")
    if used is None or int(np.ravel(used)[0]) == 0:
        return None
    n = int(np.ravel(used)[0])
    analog, arate = _analog_block(path, c, rate, frames)
    types, corners, origin, channel, cal = _plate_geometry(path, c, n, k)
    a_units = _strings(_param(c, "ANALOG", "UNITS"))
    grfs, cops, frees = [], [], []
    for p in range(n):
        kind = types[p] if p < len(types) else None
        if kind not in SUPPORTED_TYPES:
            notes.append(f"FORCE_PLATFORM {p + 1}: type {kind if kind is not None else '?'} is "
                         "not supported (types 1-4 are): plate ignored")
            continue
        ch = channel[: CHANNELS[kind], p] - 1
        if len(ch) < CHANNELS[kind] or ch.min() < 0 or ch.max() >= analog.shape[0]:
            raise DataError(f"{path}: FORCE_PLATFORM:CHANNEL of plate {p + 1} (type {kind}) refers "
                            f"to analog channel(s) {list(ch + 1)}, the file has {analog.shape[0]}")
        if kind == 4 and cal is None:
            raise DataError(f"{path}: plate {p + 1} is type 4 but FORCE_PLATFORM:CAL_MATRIX is missing")
        mu = a_units[ch[5]] if kind in (1, 2, 4) and len(a_units) > ch[5] else ""
        ms, known = _moment_scale(mu, k)
        if kind != 3 and not known:
            notes.append(f"FORCE_PLATFORM {p + 1}: moment unit {mu!r} not recognised: assumed "
                         f"N {units} (POINT:UNITS)")
        cu = a_units[ch[3]].lower() if kind == 1 and len(a_units) > ch[3] else ""
        o = orient_origin(origin[:, p].copy(), p + 1, notes) if kind != 1 else origin[:, p]
        g, cp, fr = decode_plate(kind, analog[ch].T, corners[:, :, p].T, o,
                                 None if cal is None else cal[:, :, p], ms,
                                 LENGTH_UNITS.get(cu, k))
        grfs.append(g)
        cops.append(cp)
        frees.append(fr)
    if not grfs:
        return None
    return LabPlates(grf=np.stack(grfs), cop=np.stack(cops), free_moment=np.stack(frees),
                     rate_hz=arate)


# ----------------------------------------------------------------------------- writing


def write_c3d(path: str | Path, trial: Trial, *, subject_prefix: str = "", units: str = "mm",
              first_frame: int = 1) -> Path:
    """Write `trial` (model frame) as a Vicon-like C3D; returns the path.

    units: POINT:UNITS ("mm" or "m"); subject_prefix: labels become "prefix:LASI";
    first_frame: 1-based number of the first frame in the capture (TRIAL:ACTUAL_START_FIELD; event
    times are written relative to the capture start, as Nexus does). Gaps (mask False) are written
    as zeros with residual -1. Force plates, when present, become type-2 platforms whose analog
    channels are the plate-axis ground reaction (N) and its moment (N mm or N m).
    """
    path = Path(path)
    k, valid = output_units(path, ".c3d", units, trial)
    T, M = trial.mask.shape
    xyz = np.where(valid[..., None], trial.p_WM, 0.0) * k
    pts = np.ones((4, M, T))
    pts[:3] = np.transpose(xyz, (2, 1, 0))
    residual = np.where(valid.T, 0.0, -1.0)[None]
    c = ezc3d.c3d()
    prefix = f"{subject_prefix}:" if subject_prefix else ""
    c["parameters"]["POINT"]["RATE"]["value"] = [float(trial.rate_hz)]
    c["parameters"]["POINT"]["LABELS"]["value"] = [prefix + n for n in trial.marker_names]
    c["parameters"]["POINT"]["UNITS"]["value"] = [units]
    c["data"]["points"] = pts
    c["data"]["meta_points"] = {"residuals": residual, "camera_masks": np.zeros((7, M, T), bool)}
    c["header"]["points"]["first_frame"] = int(first_frame) - 1
    _add_int(c, "TRIAL", "ACTUAL_START_FIELD", [int(first_frame), 0])
    _add_int(c, "TRIAL", "ACTUAL_END_FIELD", [int(first_frame) + T - 1, 0])
    if trial.subject or subject_prefix:
        c.add_parameter("SUBJECTS", "NAMES", [trial.subject or subject_prefix])
        c.add_parameter("SUBJECTS", "LABEL_PREFIXES", [prefix])
        _add_int(c, "SUBJECTS", "USES_PREFIXES", [int(bool(prefix))])
    if trial.height_m is not None:
        c.add_parameter("PROCESSING", "Height", float(trial.height_m * 1000.0), "subject height (mm)")
    if trial.mass_kg is not None:
        c.add_parameter("PROCESSING", "Bodymass", float(trial.mass_kg), "subject mass (kg)")
    t0 = (int(first_frame) - 1) / trial.rate_hz
    for e in trial.events:
        t = e.time_s + t0
        c.add_event([float(t // 60), float(t - 60 * (t // 60))],
                    context="Left" if e.side == "l" else "Right",
                    label="Foot Strike" if e.kind == "foot_strike" else "Foot Off",
                    subject=trial.subject or subject_prefix)
    if trial.force_plates is not None:
        _write_plates(path, c, trial, k, units)
    c.write(str(path))
    return path


def _write_plates(path: Path, c, trial: Trial, k: float, units: str) -> None:
    fp = trial.force_plates
    P, Ta = fp.grf.shape[:2]
    ratio = fp.rate_hz / trial.rate_hz
    if abs(ratio - round(ratio)) > 1e-6 or Ta != trial.num_frames * int(round(ratio)):
        raise DataError(f"{path}: force plates have {Ta} samples at {fp.rate_hz:g} Hz, which is "
                        f"not an integer multiple of {trial.num_frames} frames at {trial.rate_hz:g} Hz")
    # Plate axes as in most floor-mounted AMTI plates: x along the walkway, z down.
    R = np.diag([1.0, -1.0, -1.0])
    origin = np.array([0.0, 0.0, -0.040])  # sensor origin 40 mm below the surface
    signals, corners, origins = [], [], []
    for p in range(P):
        grf, cop, tz_sub = fp.grf[p], fp.cop[p], fp.free_moment[p]
        loaded = np.isfinite(cop).all(axis=1) & (np.abs(grf[:, 2]) >= MIN_COP_FORCE_N)
        if loaded.any():
            lo, hi = cop[loaded].min(axis=0), cop[loaded].max(axis=0)
            centre = np.array([*(0.5 * (lo[:2] + hi[:2])), float(np.median(cop[loaded, 2]))])
            half = np.maximum([0.30, 0.20], 0.5 * (hi[:2] - lo[:2]) + 0.05)
        else:
            centre, half = np.zeros(3), np.array([0.30, 0.20])
        quad = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=float) * half
        corners.append(np.array([centre + R @ np.array([qx, qy, 0.0]) for qx, qy in quad]))
        origins.append(origin)
        F_P = grf @ R  # ground reaction on the subject, plate axes (R^T = R^-1, rows of grf @ R)
        r_P = (np.where(loaded[:, None], cop, centre) - centre) @ R + origin
        tz_P = tz_sub * R[2, 2]  # the subject's vertical free moment about plate z
        M_P = np.cross(r_P, F_P) + np.outer(np.where(loaded, tz_P, 0.0), [0.0, 0.0, 1.0])
        signals.append(np.column_stack([F_P, M_P * (1000.0 if units == "mm" else 1.0)]))
    labels, analog_units = [], []
    for p in range(P):
        labels += [f"{a}{p + 1}" for a in ("Fx", "Fy", "Fz", "Mx", "My", "Mz")]
        analog_units += ["N"] * 3 + ["Nmm" if units == "mm" else "Nm"] * 3
    A = 6 * P
    c["parameters"]["ANALOG"]["RATE"]["value"] = [float(fp.rate_hz)]
    c["parameters"]["ANALOG"]["LABELS"]["value"] = labels
    c["parameters"]["ANALOG"]["SCALE"]["value"] = [1.0] * A
    c["parameters"]["ANALOG"]["UNITS"]["value"] = analog_units
    c["parameters"]["ANALOG"]["GEN_SCALE"]["value"] = [1.0]
    c["data"]["analogs"] = np.concatenate(signals, axis=1).T[None]
    _add_int(c, "FORCE_PLATFORM", "USED", [int(P)])
    _add_int(c, "FORCE_PLATFORM", "TYPE", np.full(P, 2))
    _add_int(c, "FORCE_PLATFORM", "ZERO", [1, 0])
    cor = np.stack([x.T for x in corners], axis=2) * k  # [3, 4, P]
    c.add_parameter("FORCE_PLATFORM", "CORNERS", cor)
    c.add_parameter("FORCE_PLATFORM", "ORIGIN", np.stack(origins, axis=1) * k)
    _add_int(c, "FORCE_PLATFORM", "CHANNEL", np.arange(1, A + 1).reshape(P, 6).T)

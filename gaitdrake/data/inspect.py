"""`gaitdrake data inspect`: what a recording holds once read (marker protocol, markers, gaps,
events, cycles, plates with their peak vertical force in body weights, the axes found), as a
JSON-ready dictionary."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from gaitdrake.data.cycles import detect_cycles
from gaitdrake.errors import DataError
from gaitdrake.io import mocap
from gaitdrake.io.mocap import Conversion
from gaitdrake.io.plates import peaks_bw
from gaitdrake.io.records import Trial


def inspect(path: str | Path, **kw) -> dict:
    """The JSON of `gaitdrake data inspect`: one trial's summary for a .c3d/.trc file, or
    {"path", "trials": [summary, ...], "errors": [{"path", "error"}]} for a .mat file or a
    directory (a directory's unreadable files are listed under "errors", the rest summarized).
    Keywords as read_trial."""
    path = Path(path)
    if not path.is_dir():
        pairs = mocap.convert_all(path, **kw)
        if path.suffix.lower() in (".c3d", ".trc"):
            return summarize(*pairs[0])
        return {"path": str(path), "trials": [summarize(t, c) for t, c in pairs], "errors": []}
    trials, errors = [], []
    for f in mocap.supported_files(path):
        try:
            trials += [summarize(t, c) for t, c in mocap.convert_all(f, **kw)]
        except DataError as e:
            errors.append({"path": str(f), "error": str(e)})
    return {"path": str(path), "trials": trials, "errors": errors}


def summarize(trial: Trial, conv: Conversion) -> dict:
    """Trial + Conversion -> the inspect dictionary (JSON-ready)."""
    gaps = {m: round(float(1.0 - trial.mask[:, i].mean()), 4) for i, m in enumerate(trial.marker_names)}
    events = {"left": {"foot_strike": 0, "foot_off": 0}, "right": {"foot_strike": 0, "foot_off": 0}}
    for e in trial.events:
        events["left" if e.side == "l" else "right"][e.kind] += 1
    cycles, cycle_note = ([], "static trial: no gait cycles") if conv.static and not trial.events \
        else _cycles(trial)
    return {
        "path": trial.source, "format": conv.format, "subject": trial.subject,
        "height_m": trial.height_m, "mass_kg": trial.mass_kg,
        "frames": trial.num_frames, "rate_hz": trial.rate_hz,
        "duration_s": round(trial.duration_s, 4), "units_in_file": conv.units_in_file,
        "markers": list(trial.marker_names), "missing_markers": list(conv.missing_markers),
        "all_gap_markers": list(conv.all_gap_markers), "extra_markers": list(conv.extra_markers),
        "excluded_channels": dict(conv.excluded_channels), "gaps": gaps, "events": events,
        "cycles": cycles,
        "treadmill": {"detected": conv.treadmill, "belt_speed_m_s":
                      None if conv.belt_speed_m_s is None else round(conv.belt_speed_m_s, 4),
                      "belt_speed_source": conv.belt_speed_source},
        "force_plates": 0 if trial.force_plates is None else int(trial.force_plates.grf.shape[0]),
        "plates": [] if trial.force_plates is None else peaks_bw(trial.force_plates, trial.mass_kg),
        "protocol": _protocol(trial, conv),
        "axes": {"vertical": conv.vertical, "forward": conv.forward,
                 "R_model_from_lab": np.round(conv.R_ML, 6).tolist()},
        "notes": list(trial.notes) + ([cycle_note] if cycle_note else []),
    }


def _protocol(trial: Trial, conv: Conversion) -> dict:
    """The marker protocol used: name, title, mapped {model marker: file label(s)}, derived
    {model marker: how}, approximate (mapped to a landmark near the Plug-in-Gait place), placement {model marker: how the model uses the landmark} for the
    markers the table places differently from Plug-in-Gait (and why missing ones are missing)."""
    return {"name": conv.protocol, "title": conv.protocol_title,
            "mapped": {m: conv.sources[m] for m in trial.marker_names if m not in conv.derived},
            "derived": {m: conv.sources[m] for m in conv.derived},
            "approximate": list(conv.approximate),
            "missing": list(conv.missing_markers),
            "placement": {m: v for m, v in conv.placement.items()
                          if m in trial.marker_names or m in conv.missing_markers}}


def _cycles(trial: Trial) -> tuple[list[dict], str | None]:
    try:
        found = detect_cycles(trial)
    except DataError as e:
        return [], f"no gait cycles: {e}"
    out = []
    for c in found:
        out.append({k: (round(float(getattr(c, k)), 4) if isinstance(getattr(c, k), (float, int, np.floating))
                        else getattr(c, k))
                    for k in ("side", "start_s", "end_s", "cadence_steps_per_min",
                              "stride_length_m", "speed_m_s", "stance_fraction")
                    if hasattr(c, k)})
    return out, None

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


def inspect(path, **kw) -> dict:
    """The JSON of `gaitdrake data inspect`: one trial's summary for one .c3d/.trc file (an
    unusable one raises DataError), or {"path", "trials": [summary, ...], "errors": [{"path",
    "error"}]} for a .mat file, a directory or a list of paths ("path": the list). An unusable
    file of a batch is listed under "errors" (its one-line message), the rest summarized.
    Keywords as read_trial."""
    paths = [Path(p) for p in path] if isinstance(path, (list, tuple)) else [Path(path)]
    if len(paths) == 1 and paths[0].suffix.lower() in (".c3d", ".trc") and not paths[0].is_dir():
        return summarize(*mocap.convert_all(paths[0], **kw)[0])
    batch = mocap.convert_batch(paths, **kw)
    return {"path": str(paths[0]) if len(paths) == 1 else [str(p) for p in paths],
            "trials": [summarize(t, c) for t, c in batch.pairs],
            "errors": [{"path": f, "error": f"{f}: {e}"} for f, e in batch.skipped]}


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

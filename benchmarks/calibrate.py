"""Subject calibration on the shared real subjects: calibration seconds and IK marker error of the
walking trial before (height- and mass-scaled model) and after calibration (static only, and
static + walking refinement).

Subjects: Plug-in-Gait PiG_Calibration / PiG_Motion (FlatFoot-Full), OpenSim subject01_static /
subject01_walk1 (gait2392 markers). IK figures: marker RMSE over the analysed frames (cm), the
largest per-marker RMSE (cm, and which marker), the fraction of analysed frames converged.

Run: python benchmarks/calibrate.py [--data DIR] [--json OUT]
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gaitdrake.body.calibrate import calibrate, model_targets  # noqa: E402
from gaitdrake.body.ik import trial_ik  # noqa: E402
from gaitdrake.body.skeleton import MARKERS, MarkerKinematics, load, subject_of  # noqa: E402
from gaitdrake.io.mocap import read_trial  # noqa: E402

SUBJECTS = {
    "PiG_FlatFoot": ("PiG_Calibration-FlatFoot-Full.c3d", "PiG_Motion-FlatFoot-Full.c3d"),
    "subject01": ("subject01_static.trc", "subject01_walk1.trc"),
}


def ik_figures(trial, skeleton=None, fitted=()) -> dict:
    """IK of `trial` -> {rmse_cm, max_marker_rmse_cm, max_marker, converged_fraction, per marker,
    held_out_rmse_cm: over the analysed frames not among `fitted` (the calibration's frames)}."""
    skeleton = skeleton or load(subject_of(trial))
    r = trial_ik(trial, skeleton)
    ok = r.analysed
    kin = MarkerKinematics(skeleton)
    p = np.stack([kin.positions(q) for q in r.q_raw[ok]])
    err = np.linalg.norm(p - model_targets(trial)[ok], axis=2)  # [T, 20], NaN where unseen
    per = {}
    for i, m in enumerate(MARKERS):
        e = err[:, i][np.isfinite(err[:, i])]
        if e.size:
            per[m] = float(np.sqrt(np.mean(e**2)) * 100)
    worst = max(per, key=per.get)
    held = np.ones(len(err), bool)
    held[np.searchsorted(np.flatnonzero(ok), [i for i in fitted if ok[i]])] = False
    e = err[held][np.isfinite(err[held])]
    return {"rmse_cm": r.marker_rmse_m * 100, "max_marker_rmse_cm": per[worst],
            "max_marker": worst, "converged_fraction": float(r.converged[ok].mean()),
            "held_out_rmse_cm": float(np.sqrt(np.mean(e**2)) * 100), "per_marker_rmse_cm": per}


def run_subject(data: Path, static_name: str, walk_name: str) -> dict:
    static, walk = read_trial(data / static_name), read_trial(data / walk_name)
    out = {"static": static_name, "walk": walk_name, "before": ik_figures(walk)}
    for label, w in (("static", None), ("static+walk", walk)):
        cal = calibrate(static, w)
        out[label] = {"calibration_s": cal.seconds, "fit_rmse_cm": cal.rmse_m * 100,
                      "frames": list(cal.frames), "iterations": cal.iterations,
                      "scales": cal.scales, **ik_figures(walk, load(cal.subject), cal.walk_frames_used)}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "real")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    results = {"machine": platform.processor() or platform.machine(), "subjects": {}}
    for name, (static, walk) in SUBJECTS.items():
        r = run_subject(args.data, static, walk)
        results["subjects"][name] = r
        for label in ("before", "static", "static+walk"):
            f = r[label]
            print(f"{name:14s} {label:12s} rmse {f['rmse_cm']:5.2f} cm  max marker "
                  f"{f['max_marker_rmse_cm']:5.2f} cm ({f['max_marker']})  converged "
                  f"{100 * f['converged_fraction']:5.1f} %  held-out rmse "
                  f"{f['held_out_rmse_cm']:5.2f} cm"
                  + (f"  calibration {f['calibration_s']:.1f} s" if label != "before" else ""))
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

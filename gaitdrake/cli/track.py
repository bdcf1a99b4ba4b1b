"""`gaitdrake track FILE [--cycles N] --out DIR [--json] [--preset P] [--single-start]
[--iterations K] [--refine-iterations K] [--polish-iterations K] [--scaling-after] [--no-scaling]`.

FILE: a motion-capture trial (C3D/TRC, read by gaitdrake.io.mocap) or a gaitdrake rollout `.npz`
(its simulated markers are tracked, e.g. to check the tracker on our own physics).
The preset (gaitdrake.track.presets) is "own-body" when the trial records the subject's height
and mass (the skeleton is scaled to them), "generic" otherwise; options override every one of
its starts, and the best-fitting start is kept.
Writes DIR/tracked.npz (Rollout with `measured`), DIR/track.json and DIR/tracked.rrd.

Every `gaitdrake` command registers its parser at start-up, so the modules that load torch and
Drake (readers, skeleton, tracking, recording) are imported inside the functions that use them.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from gaitdrake.errors import DataError


def register(sub) -> None:
    p = sub.add_parser("track", help="fit the physics to one trial (trajectory optimisation)")
    p.add_argument("file", type=Path, help="trial (.c3d, .trc) or rollout (.npz)")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--cycles", type=int, default=None,
                   help="track only the first N gait cycles (default: the whole trial)")
    p.add_argument("--preset", choices=("own-body", "generic"), default=None,
                   help="tracking preset (default: own-body when the trial records height and "
                        "mass, else generic; see gaitdrake.track.presets)")
    p.add_argument("--single-start", action="store_true",
                   help="run only the preset's first start (own-body: half the time)")
    p.add_argument("--iterations", type=int, default=None,
                   help="optimizer iterations per window (default: the TrackConfig default)")
    p.add_argument("--refine-iterations", type=int, default=None,
                   help="whole-trial iLQR refinement iterations after the windows "
                        "(default: the TrackConfig default; 0 = off)")
    p.add_argument("--polish-iterations", type=int, default=None,
                   help="with the scaling fitted after: refinement iterations with the scaling "
                        "in the loss at the end (default: the preset's)")
    p.add_argument("--no-scaling", action="store_true",
                   help="compare raw simulated markers (no linear scaling fit)")
    p.add_argument("--scaling-after", action="store_true",
                   help="optimise the raw markers and fit the scaling only to the result "
                        "(more robust for a trial on its own body; see TrackConfig)")
    p.add_argument("--subject", type=Path, metavar="subject.toml",
                   help="track on the calibrated body written by `gaitdrake calibrate` "
                        "(default: the skeleton scaled by the trial's height and mass)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_track)


def read_input(path: Path):
    """A Trial from a mocap file or from a rollout's simulated markers (.npz)."""
    from gaitdrake.io.mocap import read_trial
    from gaitdrake.io.records import Rollout, Trial

    if not path.exists():
        raise DataError(f"{path}: no such file")
    if path.suffix.lower() == ".npz":
        ro = Rollout.load(path)
        if not ro.marker_names:
            raise DataError(f"{path}: the rollout has no marker names")
        mask = np.isfinite(ro.markers).all(axis=2)
        return Trial(marker_names=tuple(ro.marker_names),
                     p_WM=np.where(mask[..., None], ro.markers, np.nan), mask=mask,
                     rate_hz=1.0 / ro.dt, height_m=ro.height_m, mass_kg=ro.mass_kg,
                     source=str(path))
    return read_trial(path)


def summary(result, trial, cycles: int | None) -> dict:
    """The track.json content for a TrackResult of `trial`.

    markers_tracked: the trial's model markers (only these, where measured, enter the fit);
    markers_missing: the model's markers the trial lacks; grf_vs_plates (trials with force
    plates; None without): gaitdrake.track.plates.grf_vs_plates over the tracked frames.
    """
    from gaitdrake.body.skeleton import GRAVITY, JOINTS, MARKERS
    from gaitdrake.track.plates import grf_vs_plates

    ro = result.rollout
    weight = ro.mass_kg * GRAVITY
    fz = ro.contact_force[..., 2].sum(axis=1) if ro.contact_force.size else np.zeros(0)
    frames = ro.x.shape[0]
    return {
        "file": trial.source,
        "marker_rmse_cm": 100.0 * result.marker_rmse_m,
        "initial_rmse_cm": 100.0 * result.initial_rmse_m,
        "cycles": cycles,
        "frames": frames,
        "duration_s": (frames - 1) * ro.dt,
        "seconds": result.seconds,
        "seconds_per_cycle": result.seconds / cycles if cycles else None,
        "converged": result.converged,
        "scaling": {k: v.tolist() for k, v in zip(("alpha", "beta", "gamma"), result.scaling)},
        "peak_torque_nm": dict(zip(JOINTS, np.abs(ro.u).max(axis=0).tolist())),
        "peak_vertical_grf_bw": float(fz.max() / weight) if fz.size else 0.0,
        "first_frame": ro.meta.get("first_frame"),
        "last_frame": ro.meta.get("last_frame"),
        "t0_s": ro.meta.get("t0_s"),
        "ik_segments_s": [[a * ro.dt, (b - 1) * ro.dt] for a, b in ro.meta.get("segments", [])],
        "markers_tracked": [n for j, n in enumerate(ro.marker_names) if ro.measured is not None
                            and np.isfinite(ro.measured[:, j]).all(axis=1).any()],
        "markers_missing": [m for m in MARKERS if m not in ro.marker_names],
        "grf_vs_plates": (None if trial.force_plates is None else
                          grf_vs_plates(ro, trial.force_plates, ro.meta.get("t0_s", 0.0), weight)),
    }


def _count_cycles(trial) -> int | None:
    from gaitdrake.data.cycles import detect_cycles

    try:
        found = detect_cycles(trial)
    except DataError:
        return None
    if not found:
        return 0
    return sum(c.side == found[0].side for c in found)


def _track(args) -> int:
    from gaitdrake.body.subject import read_subject
    from gaitdrake.physics import Physics
    from gaitdrake.track.presets import preset_starts, track_best
    from gaitdrake.viz.recording import record_rollouts

    subject = read_subject(args.subject)[0] if args.subject is not None else None
    trial = read_input(args.file)
    own_body = subject is not None or (trial.height_m and trial.mass_kg)
    preset = args.preset or ("own-body" if own_body else "generic")
    changes = {}
    if args.iterations is not None:
        changes["iterations"] = args.iterations
    if args.refine_iterations is not None:
        changes["refine_iterations"] = args.refine_iterations
    if args.polish_iterations is not None:
        changes["polish_iterations"] = args.polish_iterations
    if args.scaling_after:
        changes["scaling_in_loss"] = False
    if args.no_scaling:
        changes["fit_scaling"] = False
    starts = preset_starts(preset)[:1 if args.single_start else None]
    configs = [dataclasses.replace(c, **changes) for c in starts]
    if args.out.exists() and not args.out.is_dir():
        raise DataError(f"{args.out}: exists and is not a directory")
    if subject is None:
        result = track_best(trial, configs, cycles=args.cycles, progress=True)
    else:
        with Physics(subject, workers=0) as physics:
            result = track_best(trial, configs, physics=physics, cycles=args.cycles, progress=True)
    args.out.mkdir(parents=True, exist_ok=True)
    result.rollout.save(args.out / "tracked.npz")
    cycles = args.cycles if args.cycles is not None else _count_cycles(trial)
    info = summary(result, trial, cycles)
    info.update(preset=preset, start=result.rollout.meta["start"],
                starts_rmse_cm=result.rollout.meta["starts_rmse_cm"])
    losses = {f"track_loss_window_{i}": np.asarray(h) for i, h in enumerate(result.history)}
    if result.refine_history:
        losses["track_loss_refine"] = np.asarray(result.refine_history)
    if result.polish_history:
        losses["track_loss_polish"] = np.asarray(result.polish_history)
    record_rollouts(args.out / "tracked.rrd", [result.rollout], names=["tracked"], losses=losses)
    info["recording"] = str(args.out / "tracked.rrd")
    (args.out / "track.json").write_text(json.dumps(info, indent=2))
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        print(f"tracked {info['frames']} frames ({cycles if cycles is not None else '?'} cycles): "
              f"marker RMSE {info['marker_rmse_cm']:.2f} cm "
              f"(warm start {info['initial_rmse_cm']:.2f} cm), {info['seconds']:.1f} s, "
              f"converged={info['converged']}")
        g = info["grf_vs_plates"]
        if g is not None and g["samples"]:
            print(f"simulated vs plate vertical GRF: RMSE {g['rmse_pct_bw']['z']:.1f} % BW, "
                  f"r = {g['correlation']['z']}, {g['samples']} samples "
                  f"({g['unmatched_samples']} with no simulated foot on the plate)")
        print(f"wrote {args.out}/tracked.npz, track.json, tracked.rrd")
    return 0

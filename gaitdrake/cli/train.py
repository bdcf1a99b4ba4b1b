"""`gaitdrake train`, `gaitdrake evaluate` and `gaitdrake synthesize`.

    gaitdrake train --config FILE.toml --out RUN_DIR [--resume]
    gaitdrake evaluate RUN_DIR --data PATH... [--window-s S [--stride-s S] | --whole] [--json] [--out FILE.json]
    gaitdrake synthesize RUN_DIR --n N [--condition cadence=110] [--frames T] [--seed S] --out DIR [--json]

The JSON keys of `evaluate --json` and `synthesize --json` are in EVALUATE_KEYS and
SYNTHESIZE_KEYS below (also shown by `--help`).

Data-parallel training: `torchrun --nproc_per_node=K -m gaitdrake.cli.main train ...` (gloo).
The config is read and checked before torch and Drake are imported (they are imported when a
command runs, so that `gaitdrake --help` and the other commands start fast).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from gaitdrake.vae import config


EVALUATE_KEYS = """JSON keys (--json, --out), stable:
  windows      windows evaluated          diverged   how many diverged in simulation (counted,
                                                     never an error: the command exits 0)
  rmse_cm_mean, rmse_cm_sd   marker RMSE (cm) over the windows that simulated throughout
                             (null if none did)
  rmse_to_divergence_cm_mean, rmse_to_divergence_cm_sd   over every window, a diverged one
                             scored over its frames before the divergence (optimistic)
  frames_simulated_fraction  share of all window frames simulated before a divergence
  per_marker_rmse_cm   {marker: cm} over the windows that simulated
  n_windows, failed_windows  windows that simulated / diverged
  window_frames (null with --whole), dt (s)
  per_sequence  [{source, start, frames, rmse_cm (null if diverged), rmse_to_divergence_cm,
                 diverged_step (null if not)}]
  divergences   [{source, start, frames, step (simulator step that failed), time_s
                 (simulated before it), reason}]"""

SYNTHESIZE_KEYS = """JSON keys (--json): out, n, frames, dt, written, diverged, samples [{name, frames
(written; 0 if none), diverged, step (simulator step that failed, or null), time_s, reason,
pelvis_z_min_m (lowest pelvis height written: a body fallen through the floor, which only the
feet touch, reads far below standing), npz, c3d}]. A diverged sample is written up to its last frame inside the bounds; the command exits 0."""


def register(sub) -> None:
    p = sub.add_parser("train", help="train a physics VAE (or the kinematic baseline) from a TOML config")
    p.add_argument("--config", type=Path, help="run config (TOML); not needed with --resume")
    p.add_argument("--out", type=Path, required=True, help="run folder")
    p.add_argument("--resume", action="store_true", help="continue from RUN_DIR/checkpoint.pt")
    p.add_argument("--strict", action="store_true", help="exit 2 when any data file is unusable")
    p.set_defaults(func=_train)

    e = sub.add_parser("evaluate", help="marker RMSE (cm) of a trained run on trial files",
                       epilog=EVALUATE_KEYS, formatter_class=argparse.RawDescriptionHelpFormatter)
    e.add_argument("run_dir", type=Path)
    e.add_argument("--data", nargs="+", required=True, help="C3D/TRC/.mat trial files or folders")
    how = e.add_mutually_exclusive_group()
    how.add_argument("--window-s", type=float, metavar="S",
                     help="windows of S seconds (default: the run's eval_length frames)")
    how.add_argument("--whole", action="store_true",
                     help="each whole trial, first to last frame, as one window")
    e.add_argument("--stride-s", type=float, metavar="S",
                   help="seconds between window starts (default: the window length)")
    e.add_argument("--strict", action="store_true", help="exit 2 when any data file is unusable")
    e.add_argument("--json", action="store_true", help="print JSON (keys below)")
    e.add_argument("--out", type=Path, help="also write the JSON result here")
    e.set_defaults(func=_evaluate)

    s = sub.add_parser("synthesize", help="sample gaits from the prior and simulate them",
                       epilog=SYNTHESIZE_KEYS)
    s.add_argument("run_dir", type=Path)
    s.add_argument("--n", type=int, default=4, help="number of samples")
    s.add_argument("--condition", action="append", default=[], metavar="NAME=VALUE",
                   help="condition value, e.g. cadence=110 (steps/min); repeatable")
    s.add_argument("--frames", type=int, help="frames per sample (default: the run's eval_length)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", type=Path, required=True, help="output folder (.npz and .c3d)")
    s.add_argument("--json", action="store_true", help="print the JSON report of every sample")
    s.set_defaults(func=_synthesize)


def _train(args) -> int:
    if args.config is None and not args.resume:
        raise ValueError("--config is required (or --resume an existing run)")
    cfg = config.load(args.config) if args.config is not None else None
    from gaitdrake.vae.run import load_data  # heavy: after the config has been checked
    from gaitdrake.vae.train import train

    data = None
    if args.strict:  # check every data file before training starts (resume: the run's config)
        data = load_data(cfg if cfg is not None else config.load(args.out / "config.toml"),
                         strict=True)
    result = train(cfg, args.out, resume=args.resume, data=data)
    keys = ("test_rmse_cm_mean", "test_rmse_cm_sd", "best_val_rmse_cm")
    print(json.dumps({k: result[k] for k in keys if k in result}))
    return 0


def _parse_condition(items: list[str]) -> dict:
    out = {}
    for it in items:
        name, sep, value = it.partition("=")
        if not sep or not name:
            raise ValueError(f"--condition {it!r}: expected NAME=VALUE, e.g. cadence=110")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise ValueError(f"--condition {it!r}: {value!r} is not a number") from None
    return out


def _evaluate(args) -> int:
    from gaitdrake.vae.evaluate import evaluate_run  # heavy: when the command runs

    res = evaluate_run(args.run_dir, args.data, window_s=args.window_s, stride_s=args.stride_s,
                       whole=args.whole, strict=args.strict)
    if args.out:
        args.out.write_text(json.dumps(res, indent=2))
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    what = ("whole trials" if res["window_frames"] is None else
            f"windows of {res['window_frames']} frames ({res['window_frames'] * res['dt']:g} s)")
    print(f"{res['windows']} {what}, {res['diverged']} diverged: marker RMSE "
          f"{_cm(res, 'rmse_cm')} over the {res['n_windows']} that simulated; "
          f"{_cm(res, 'rmse_to_divergence_cm')} over all up to any divergence "
          f"({100 * res['frames_simulated_fraction']:.0f}% of frames simulated)")
    for s in res["per_sequence"]:
        r = "diverged" if s["rmse_cm"] is None else f"{s['rmse_cm']:.2f} cm"
        print(f"  {s['source']} @ frame {s['start']} ({s['frames']} frames): {r}")
    for d in res["divergences"]:
        print(f"  diverged: {d['source']} @ frame {d['start']}: {d['reason']}")
    print("per marker (cm): " + " ".join(f"{m}={v:.1f}" for m, v in res["per_marker_rmse_cm"].items()
                                          if v is not None))
    return 0


def _cm(res: dict, key: str) -> str:
    """"m ± sd cm" of res[key_mean], res[key_sd]; "-" when no window was scored."""
    mean, sd = res[f"{key}_mean"], res[f"{key}_sd"]
    return "-" if mean is None else f"{mean:.2f} ± {sd:.2f} cm"


def _synthesize(args) -> int:
    from gaitdrake.vae.evaluate import synthesize_samples  # heavy: when the command runs

    rep = synthesize_samples(args.run_dir, args.n, args.out, frames=args.frames, seed=args.seed,
                             condition=_parse_condition(args.condition) or None)
    if args.json:
        print(json.dumps(rep, indent=2))
        return 0
    for s in rep["samples"]:
        wrote = (f"{s['frames']} frames, pelvis height >= {s['pelvis_z_min_m']:.2f} m"
                 if s["frames"] else "nothing written")
        print(f"{s['name']}: {wrote}" + (f"; diverged ({s['reason']})" if s["diverged"] else ""))
    print(f"{rep['written']} of {rep['n']} samples written to {rep['out']} "
          f"({rep['diverged']} diverged before {rep['frames']} frames)")
    return 0

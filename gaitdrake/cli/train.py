"""`gaitdrake train`, `gaitdrake evaluate` and `gaitdrake synthesize`.

    gaitdrake train --config FILE.toml --out RUN_DIR [--resume]
    gaitdrake evaluate RUN_DIR --data PATH... [--json] [--out FILE.json]
    gaitdrake synthesize RUN_DIR --n N [--condition cadence=110] [--frames T] [--seed S] --out DIR

Data-parallel training: `torchrun --nproc_per_node=K -m gaitdrake.cli.main train ...` (gloo).
The config is read and checked before torch and Drake are imported (they are imported when a
command runs, so that `gaitdrake --help` and the other commands start fast).
"""
from __future__ import annotations

import json
from pathlib import Path

from gaitdrake.vae import config


def register(sub) -> None:
    p = sub.add_parser("train", help="train a physics VAE (or the kinematic baseline) from a TOML config")
    p.add_argument("--config", type=Path, help="run config (TOML); not needed with --resume")
    p.add_argument("--out", type=Path, required=True, help="run folder")
    p.add_argument("--resume", action="store_true", help="continue from RUN_DIR/checkpoint.pt")
    p.set_defaults(func=_train)

    e = sub.add_parser("evaluate", help="marker RMSE (cm) of a trained run on trial files")
    e.add_argument("run_dir", type=Path)
    e.add_argument("--data", nargs="+", required=True, help="C3D/TRC/.mat trial files or folders")
    e.add_argument("--json", action="store_true", help="print JSON")
    e.add_argument("--out", type=Path, help="also write the JSON result here")
    e.set_defaults(func=_evaluate)

    s = sub.add_parser("synthesize", help="sample gaits from the prior and simulate them")
    s.add_argument("run_dir", type=Path)
    s.add_argument("--n", type=int, default=4, help="number of samples")
    s.add_argument("--condition", action="append", default=[], metavar="NAME=VALUE",
                   help="condition value, e.g. cadence=110 (steps/min); repeatable")
    s.add_argument("--frames", type=int, help="frames per sample (default: the run's eval_length)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", type=Path, required=True, help="output folder (.npz and .c3d)")
    s.set_defaults(func=_synthesize)


def _train(args) -> int:
    if args.config is None and not args.resume:
        raise ValueError("--config is required (or --resume an existing run)")
    cfg = config.load(args.config) if args.config is not None else None
    from gaitdrake.vae.train import train  # heavy: after the config has been checked

    result = train(cfg, args.out, resume=args.resume)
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

    res = evaluate_run(args.run_dir, args.data)
    if args.out:
        args.out.write_text(json.dumps(res, indent=2))
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print(f"{res['n_windows']} windows of {res['window_frames']} frames: marker RMSE "
          f"{res['rmse_cm_mean']:.2f} ± {res['rmse_cm_sd']:.2f} cm"
          + (f" ({res['failed_windows']} diverged)" if res["failed_windows"] else ""))
    for s in res["per_sequence"]:
        print(f"  {s['source']} @ frame {s['start']}: {s['rmse_cm']:.2f} cm")
    print("per marker (cm): " + " ".join(f"{m}={v:.1f}" for m, v in res["per_marker_rmse_cm"].items()
                                          if v is not None))
    return 0


def _synthesize(args) -> int:
    from gaitdrake.vae.evaluate import synthesize  # heavy: when the command runs

    paths = synthesize(args.run_dir, args.n, args.out, condition=_parse_condition(args.condition) or None,
                       frames=args.frames, seed=args.seed)
    print(f"wrote {len(paths)} files to {args.out}")
    return 0

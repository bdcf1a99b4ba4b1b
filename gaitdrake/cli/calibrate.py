"""`gaitdrake calibrate TRIAL [--static STATIC] --out subject.toml [--mass KG] [--height M]`.

Fits per-segment scales and per-marker offsets of the subject (gaitdrake.body.calibrate): on
STATIC's frames then refined over TRIAL's walking frames (body and poses together), or on TRIAL's
frames alone without --static. Writes subject.toml (gaitdrake.body.subject) and prints one line.
"""
from __future__ import annotations

import json
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("calibrate", help="fit segment scales and marker offsets of a subject "
                                         "-> subject.toml")
    p.add_argument("trial", type=Path, metavar="TRIAL", help="walking .c3d/.trc marker trial")
    p.add_argument("--static", type=Path, metavar="STATIC",
                   help="static (standing) trial of the same subject, fitted first")
    p.add_argument("--out", type=Path, required=True, metavar="subject.toml")
    p.add_argument("--mass", type=float, metavar="KG", help="subject mass (default: the file's)")
    p.add_argument("--height", type=float, metavar="M", help="subject height (default: the file's)")
    p.add_argument("--mapping", type=Path, metavar="FILE.toml",
                   help="TOML marker mapping (default: the protocol recognised)")
    p.add_argument("--frames", type=int, default=8, help="static frames fitted (default 8)")
    p.add_argument("--walk-frames", type=int, default=24,
                   help="walking frames fitted (default 24)")
    p.add_argument("--json", action="store_true", help="print the calibration as JSON")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from gaitdrake.body.calibrate import calibrate
    from gaitdrake.body.subject import write_subject
    from gaitdrake.errors import DataError
    from gaitdrake.io.mocap import read_trial

    for name, value in (("--frames", args.frames), ("--walk-frames", args.walk_frames)):
        if value < 1:
            raise DataError(f"{name} must be at least 1, got {value}")
    walk = read_trial(args.trial, mapping=args.mapping)
    if args.static is not None:
        cal = calibrate(read_trial(args.static, mapping=args.mapping), walk, frames=args.frames,
                        walk_frames=args.walk_frames, height_m=args.height, mass_kg=args.mass)
    else:
        cal = calibrate(walk, frames=args.walk_frames, height_m=args.height, mass_kg=args.mass,
                        floor=False)
    write_subject(args.out, cal.subject, cal.protocol, cal.sources)
    if args.json:
        print(json.dumps({"out": str(args.out), "height_m": cal.height_m, "mass_kg": cal.mass_kg,
                          "protocol": cal.protocol, "scales": cal.scales,
                          "offsets_m": {m: list(map(float, d)) for m, d in cal.offsets.items()},
                          "fit_rmse_m": cal.rmse_m, "seconds": cal.seconds,
                          "frames": list(cal.frames), "iterations": cal.iterations}, indent=2))
    else:
        scales = " ".join(f"{k} {v:.3f}" for k, v in cal.scales.items())
        print(f"{args.out}: {cal.height_m:.3g} m, {cal.mass_kg:.3g} kg, fit RMSE "
              f"{100 * cal.rmse_m:.2f} cm over {cal.frames[0]} + {cal.frames[1]} frames in "
              f"{cal.seconds:.1f} s; scales {scales}")
    return 0

"""`gaitdrake data inspect PATH... [--json] [--strict]` and `gaitdrake data synth --out DIR ...`.

Several paths, a directory or a Lencioni .mat file are a batch: an unusable file is listed
under "errors" of the JSON, reported in one line on stderr and skipped, then a summary line
(exit 0 when one file was usable; --strict: exit 2 when any was not)."""
from __future__ import annotations

import json

# The readers and the synthetic corpus (Drake, scipy) are imported when the command runs, not
# when `gaitdrake` builds its parser: every other subcommand would pay for them.


def register(sub) -> None:
    p = sub.add_parser("data", help="motion-capture files: inspect them, make the synthetic corpus")
    dsub = p.add_subparsers(dest="data_command", required=True)

    ins = dsub.add_parser("inspect", help="what a .c3d/.trc/.mat file (or a directory) holds, "
                                          "as the reader converts it")
    ins.add_argument("paths", nargs="+", metavar="PATH",
                     help="a .c3d, .trc or Lencioni SubjectN.mat file, or a directory (several "
                          "allowed: an unusable file is reported on stderr and skipped)")
    ins.add_argument("--json", action="store_true", help="print the full JSON summary")
    ins.add_argument("--strict", action="store_true",
                     help="exit 2 when any file of a batch is unusable (default: skip it)")
    ins.add_argument("--mapping", help="TOML marker mapping {model_marker = \"file label\"}")
    ins.add_argument("--vertical", help="lab vertical axis, e.g. +Y (default: detected)")
    ins.add_argument("--forward", help="lab walking direction, e.g. -Z (default: detected)")
    ins.add_argument("--belt-speed", type=float, help="treadmill belt speed (m/s); implies treadmill")
    ins.add_argument("--grf", help="OpenSim ground-reaction .mot for a .trc file (default: "
                                   "<trial>_grf.mot beside it, if there is one)")
    tm = ins.add_mutually_exclusive_group()
    tm.add_argument("--treadmill", dest="treadmill", action="store_true", default=None,
                    help="treat as a treadmill trial (default: decided from pelvis progression)")
    tm.add_argument("--overground", dest="treadmill", action="store_false",
                    help="treat as an overground trial")
    ins.set_defaults(func=_inspect)

    syn = dsub.add_parser("synth", help="write the built-in synthetic corpus (Vicon-like C3D)")
    syn.add_argument("--out", required=True, help="output directory")
    syn.add_argument("--subjects", type=int, default=10, help="number of subjects")
    syn.add_argument("--trials", type=int, default=4, help="trials per subject")
    syn.add_argument("--seed", type=int, default=0, help="random seed (the corpus is deterministic)")
    syn.set_defaults(func=_synth)


def _inspect(args) -> int:
    from gaitdrake.data.inspect import inspect
    from gaitdrake.io.mocap import check_usable, finish_batch, reason_of

    paths = args.paths[0] if len(args.paths) == 1 else args.paths
    d = inspect(paths, mapping=args.mapping, vertical=args.vertical, forward=args.forward,
                belt_speed=args.belt_speed, treadmill=args.treadmill, grf=args.grf)
    batch = "trials" in d  # a .mat file, a directory or several paths
    skipped = [(e["path"], reason_of(e["error"], e["path"])) for e in d.get("errors", [])]
    if batch:
        check_usable(skipped, len(d["trials"]) + len(skipped))
    if args.json:
        print(json.dumps(d, indent=2))
    else:
        for t in d.get("trials", [d]):
            _print_summary(t)
    if batch:  # each skipped file and a summary on stderr; --strict: exit 2 if any
        finish_batch(skipped, len(d["trials"]) + len(skipped), strict=args.strict)
    return 0


def _print_summary(d: dict) -> None:
    print(f"{d['path']}: {d['frames']} frames at {d['rate_hz']:g} Hz ({d['duration_s']:.2f} s), "
          f"file units {d['units_in_file']}")
    who = [x for x in (d["subject"], d["height_m"] and f"{d['height_m']:.2f} m",
                       d["mass_kg"] and f"{d['mass_kg']:.1f} kg") if x]
    if who:
        print("  subject: " + ", ".join(who))
    proto = d["protocol"]
    print(f"  protocol: {proto['title']} ({len(proto['mapped'])} mapped, {len(proto['derived'])} "
          f"derived, {len(proto['missing'])} missing)")
    print(f"  markers ({len(d['markers'])}): {' '.join(d['markers'])}")
    for m, how in proto["derived"].items():
        print(f"  derived {m}: {how}")
    if d["missing_markers"]:
        print(f"  missing: {' '.join(d['missing_markers'])}")
    gappy = {m: f for m, f in d["gaps"].items() if f > 0}
    if gappy:
        print("  gaps: " + ", ".join(f"{m} {100 * f:.1f}%" for m, f in gappy.items()))
    ev = d["events"]
    print("  events: " + ", ".join(f"{side} {n} {kind.replace('_', ' ')}" for side in ("left", "right")
                                   for kind, n in ev[side].items()))
    axes = d["axes"]
    tm = d["treadmill"]
    print(f"  axes: vertical lab {axes['vertical']}, forward lab {axes['forward']}; "
          + (f"treadmill, belt {tm['belt_speed_m_s']:.3f} m/s ({tm['belt_speed_source']})"
             if tm["detected"] else "overground"))
    print(f"  force plates: {d['force_plates']}")
    for p in d["plates"]:
        bw = "" if p["peak_vertical_bw"] is None else f" = {p['peak_vertical_bw']:.2f} body weights"
        print(f"  plate {p['plate']}: peak vertical force {p['peak_vertical_n']:.0f} N{bw}, "
              f"loaded {p['loaded_s']:.2f} s")
    nan = float("nan")
    for c in d["cycles"]:
        print(f"  cycle {c.get('side', '?')} {c.get('start_s', nan):.2f}-{c.get('end_s', nan):.2f} s:"
              f" cadence {c.get('cadence_steps_per_min', nan):.1f} steps/min, stride "
              f"{c.get('stride_length_m', nan):.2f} m, speed {c.get('speed_m_s', nan):.2f} m/s")
    for n in d["notes"]:
        print(f"  note: {n}")


def _synth(args) -> int:
    from gaitdrake.data.synth import generate_corpus

    if args.subjects < 1 or args.trials < 1:
        raise ValueError("--subjects and --trials must be at least 1")
    paths = generate_corpus(args.out, args.subjects, args.trials, args.seed)
    print(f"wrote {len(paths)} trial file(s) to {args.out}")
    return 0

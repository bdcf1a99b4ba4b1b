"""`gaitdrake audit PATH... [--json] [--report DIR] [--mu 0.8] [--mapping FILE.toml] [--strict]`.

Physics-consistency audit of rollouts and marker trials (files, or folders: their .npz, .c3d and
.trc files). An unusable file is reported in one line on stderr and skipped, then a summary line.
Exit status: 0 when some input was audited (whatever the verdicts); with --strict, 2 when any
file was unusable, else 1 when some gait's overall verdict is "fail"; 2 when no input was usable
(one line on stderr, no traceback).
"""
from __future__ import annotations

import json
from pathlib import Path

# The audit library (Drake, matplotlib) is imported when the command runs, not when `gaitdrake`
# builds its parser: every other subcommand would pay for it.

AUDITED = (".npz", ".c3d", ".trc")  # the files of a folder that are audited


def register(sub) -> None:
    p = sub.add_parser("audit", help="physics-consistency audit of rollouts (.npz) or marker "
                                     "trials (.c3d/.trc)")
    p.add_argument("paths", nargs="+", type=Path, metavar="PATH",
                   help="rollout .npz, .c3d/.trc marker trial, or a folder of them")
    p.add_argument("--json", action="store_true", help="print a JSON list, one object per input")
    p.add_argument("--report", type=Path, metavar="DIR",
                   help="write report.md, plots and OpenSim exports (.trc, .mot) into DIR")
    p.add_argument("--mu", type=float, default=0.8, help="friction coefficient (default 0.8)")
    p.add_argument("--mapping", type=Path, metavar="FILE.toml",
                   help="marker trials: TOML marker mapping (default: the protocol recognised)")
    p.add_argument("--subject", type=Path, metavar="subject.toml",
                   help="marker trials: the calibrated body written by `gaitdrake calibrate` "
                        "(default: the skeleton scaled by the trial's height and mass)")
    p.add_argument("--strict", action="store_true",
                   help="for CI: exit 2 when any file is unusable, 1 when any gait's overall "
                        "verdict is fail")
    p.set_defaults(func=_run)


def _line(res) -> str:
    m, v = res.metrics, res.verdicts

    def val(key, unit=""):
        return "n/a" if m.get(key) is None else f"{m[key]:.3g}{' ' + unit if unit else ''}"

    return (f"{res.name}: {v['overall'].upper()}  residual force peak {val('residual_force_peak_n', 'N')} "
            f"(rms {val('residual_force_rms_n', 'N')}), moment peak {val('residual_moment_peak_nm', 'N m')}, "
            f"penetration {val('penetration_max_mm', 'mm')}, floating {val('floating_max_mm', 'mm')}, "
            f"skate {val('foot_skate_mm_per_frame', 'mm/frame')}, friction {val('friction_cone_violation')}, "
            f"limits {val('joint_limit_violation_deg_s', 'deg s')}, peak vGRF {val('peak_vgrf_bw', 'BW')}, "
            f"IK RMSE {val('ik_marker_rmse_cm', 'cm')}" + _trial_line(m))


def _trial_line(m: dict) -> str:
    """A marker trial's IK coverage and force-plate comparison (empty for rollouts)."""
    if "segments" not in m:
        return ""
    text = (f"\n  IK converged {m['ik_converged_pct']:.3g} % of {m['num_frames']} analysed frames "
            f"({m['frames_analysed_pct']:.3g} % of the file, {len(m['segments'])} segment(s): "
            + ", ".join(f"{s['start_s']:.2f}-{s['stop_s']:.2f} s" for s in m["segments"]) + ")")
    if m.get("ik_markers_missing"):
        text += "; markers never seen: " + " ".join(m["ik_markers_missing"])
    g = m.get("grf_vs_plates")
    if g is not None:
        peak = g.get("measured_peak_vgrf_bw")
        text += f"\n  plates: measured peak vGRF {'n/a' if peak is None else f'{peak:.3g}'} BW, "
        text += ("estimated vs measured RMSE " + ", ".join(f"{k} {v:.3g}" for k, v in
                                                          g["rmse_pct_bw"].items()) + " % BW"
                 if "rmse_pct_bw" in g else f"no comparison: {g['reason']}")
    return text


def _run(args) -> int:
    from gaitdrake.audit.core import audit_path
    from gaitdrake.audit.report import write_report
    from gaitdrake.body.skeleton import load
    from gaitdrake.body.subject import read_subject
    from gaitdrake.io.mocap import BATCH_ERRORS, check_usable, expand, finish_batch, reason_of

    if not args.mu > 0:
        raise ValueError(f"--mu must be positive, got {args.mu}")
    read = {"mapping": args.mapping} if args.mapping is not None else {}
    skeleton = load(read_subject(args.subject)[0]) if args.subject is not None else None
    skipped: list = []
    results = []
    for p in expand(args.paths, AUDITED, skipped):
        try:
            results.append(audit_path(p, mu=args.mu, skeleton=skeleton, **read))
        except BATCH_ERRORS as e:
            skipped.append((str(p), reason_of(e, p)))
    check_usable(skipped, len(results) + len(skipped))
    if args.json:
        print(json.dumps([r.to_json() for r in results], indent=2))
    else:
        for r in results:
            print(_line(r))
            bad = [k for k, s in r.verdicts.items() if s != "pass" and k != "overall"]
            if bad:
                print("  not passing: " + ", ".join(f"{k} ({r.verdicts[k]})" for k in bad))
    if args.report is not None:
        path = write_report(args.report, results)
        if not args.json:
            print(f"wrote {path}")
    finish_batch(skipped, len(results) + len(skipped), strict=args.strict)
    failed = any(r.verdicts["overall"] == "fail" for r in results)
    return 1 if args.strict and failed else 0

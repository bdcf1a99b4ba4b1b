"""`gaitdrake view PATH... [--out FILE.rrd] [--last N] [--png FILE.png] [--mapping FILE.toml] [--strict] [--spawn]`.

PATH is a motion-capture trial (.c3d/.trc), a rollout (.npz), a training run folder, whose
newest `reconstructions/*.npz` (by modification time, then name) are recorded side by side
with the run's metrics.jsonl curves as training losses, a folder of rollouts or of trials, or
several trial or rollout files (with --out). An unusable file among several is reported in one
line on stderr and skipped (--strict: exit 2), then a summary line.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from gaitdrake.errors import DataError

# The recording library (Rerun, Drake) is imported when the command runs, not when `gaitdrake`
# builds its parser: every other subcommand would pay for it.

TRIAL_SUFFIXES = (".c3d", ".trc")


def register(sub) -> None:
    p = sub.add_parser("view", help="write a Rerun recording (.rrd) of trials, rollouts or a "
                                    "run folder's newest reconstructions")
    p.add_argument("paths", nargs="+", type=Path, metavar="PATH",
                   help="a .c3d/.trc trial, a rollout .npz, a run folder, a folder of rollout "
                        ".npz or of trial files, or several trial or rollout files")
    p.add_argument("--out", type=Path, default=None,
                   help="output .rrd (default: the input with suffix .rrd, or FOLDER/view.rrd; "
                        "needed for several files)")
    p.add_argument("--last", type=int, default=4,
                   help="run folder: how many of the newest reconstructions to record (default 4)")
    p.add_argument("--png", type=Path, default=None,
                   help="also write a stick-figure sequence of the (first) rollout to this PNG")
    p.add_argument("--mapping", type=Path, metavar="FILE.toml",
                   help="trial: TOML marker mapping (default: the protocol recognised)")
    p.add_argument("--strict", action="store_true",
                   help="exit 2 when any file is unusable (default: report it and skip it)")
    p.add_argument("--spawn", action="store_true",
                   help="open the Rerun viewer on the written file, if it is installed")
    p.set_defaults(func=_view)


def _view(args) -> int:
    from gaitdrake.viz.stickfigure import stick_figure_png

    files, out, losses = _inputs(args)
    trials = [f for f in files if f.suffix.lower() in TRIAL_SUFFIXES]
    if trials and len(trials) != len(files):
        raise DataError("view records trials or rollouts, not both: give one kind")
    if args.png is not None and trials:
        raise DataError(f"{trials[0]}: --png draws rollouts; a trial has no skeleton state")
    rollouts, what = (_record_trials if trials else _record_rollouts)(files, out, args, losses)
    print(f"wrote {out}: {what}")
    if args.png is not None:
        print(f"wrote {stick_figure_png(args.png, rollouts[0])}")
    if args.spawn:
        _spawn(out)
    return 0


def _inputs(args) -> tuple[list[Path], Path, dict]:
    """(files to record, output .rrd, a run folder's training curves) of the command line."""
    from gaitdrake.viz.recording import run_losses

    paths: list[Path] = args.paths
    for path in paths:
        if not path.exists():
            raise DataError(f"{path}: no such file or folder")
    if len(paths) > 1:
        if args.out is None:
            raise DataError("--out FILE.rrd is needed to record several files")
        return list(paths), args.out, {}
    path = paths[0]
    if not path.is_dir():
        if path.suffix.lower() not in (".npz", *TRIAL_SUFFIXES):
            raise DataError(f"{path}: cannot view a '{path.suffix}' file; expected .c3d, .trc, "
                            ".npz or a run folder")
        return [path], args.out or path.with_suffix(".rrd"), {}
    out = args.out or path / "view.rrd"
    if (path / "reconstructions").is_dir() or any(path.glob("*.npz")):
        return newest_reconstructions(path, args.last), out, run_losses(path)
    return sorted(f for f in path.iterdir() if f.is_file() and f.suffix.lower() in TRIAL_SUFFIXES
                  ) or newest_reconstructions(path, args.last), out, {}


def _record_trials(files: list[Path], out: Path, args, losses) -> tuple[list, str]:
    """Read the trials (skipping and reporting unusable ones) and record them; -> ([], what)."""
    from gaitdrake.io.mocap import read_batch
    from gaitdrake.viz.recording import record_trial, record_trials

    read = {} if args.mapping is None else {"mapping": args.mapping}
    trials = read_batch(files, strict=args.strict, **read).trials
    if len(files) == 1:
        record_trial(out, trials[0], name=files[0].stem)
        t = trials[0]
        return [], f"trial {files[0].name} ({t.num_frames} frames, {len(t.marker_names)} markers)"
    record_trials(out, trials, _stems(trials))
    return [], f"{len(trials)} trial(s) from {files[0].parent}"


def _record_rollouts(files: list[Path], out: Path, args, losses) -> tuple[list, str]:
    """Load the rollouts (skipping and reporting unusable ones) and record them."""
    from gaitdrake.io.mocap import BATCH_ERRORS, finish_batch, reason_of
    from gaitdrake.io.records import Rollout
    from gaitdrake.viz.recording import record_rollouts

    rollouts, names, skipped = [], [], []
    for f in files:
        try:
            rollouts.append(Rollout.load(f))
            names.append(f.stem)
        except BATCH_ERRORS as e:
            skipped.append((str(f), reason_of(e, f)))
    finish_batch(skipped, len(files), strict=args.strict)
    record_rollouts(out, rollouts, names, losses=losses or None)
    if len(files) == 1 and not losses:
        return rollouts, f"rollout {files[0].name} ({rollouts[0].u.shape[0]} steps)"
    return rollouts, (f"{len(rollouts)} rollout(s) from {files[0].parent}"
                      + (f", {len(losses)} training curve(s)" if losses else ""))


def _stems(trials) -> list[str]:
    """Distinct entity names for trials: their file stems (a Lencioni recording: its source)."""
    names = [Path(t.source).stem if t.source else f"trial_{i}" for i, t in enumerate(trials)]
    return names if len(set(names)) == len(names) else [f"{n}_{i}" for i, n in enumerate(names)]


def newest_reconstructions(run_dir: Path, last: int) -> list[Path]:
    """The `last` newest RUN_DIR/reconstructions/*.npz (mtime, then name), oldest first; a folder
    without reconstructions/ (e.g. `gaitdrake synthesize` output) gives its own *.npz."""
    if last < 1:
        raise DataError(f"--last {last}: expected at least 1")
    recon = run_dir / "reconstructions"
    if recon.is_dir():
        files = sorted(recon.glob("*.npz"), key=lambda f: (f.stat().st_mtime, f.name))
        if not files:
            raise DataError(f"{recon}: no reconstruction .npz files yet")
        return files[-last:]
    files = sorted(run_dir.glob("*.npz"), key=lambda f: (f.stat().st_mtime, f.name))
    if not files:
        raise DataError(f"{run_dir}: not a run folder (no reconstructions/ inside) and no "
                        "rollout .npz files in it")
    return files[-last:]


def _spawn(out: Path) -> None:
    """Open the Rerun viewer (shipped in the rerun-sdk wheel as rerun_cli) on `out`, detached."""
    try:  # the viewer binary ships in the rerun-sdk wheel, but a trimmed install may lack it
        import rerun_cli
        viewer = Path(rerun_cli.__file__).parent / ("rerun.exe" if os.name == "nt" else "rerun")
    except ImportError:
        viewer = None
    viewer = str(viewer) if viewer is not None and viewer.exists() else shutil.which("rerun")
    if viewer is None:
        print(f"gaitdrake: no Rerun viewer installed; open {out} with `rerun {out}`", file=sys.stderr)
        return
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                  or os.environ.get("WAYLAND_DISPLAY")):
        print(f"gaitdrake: no display for the viewer; open {out} on a machine with one",
              file=sys.stderr)
        return
    try:
        subprocess.Popen([viewer, str(out)], start_new_session=True,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    except OSError as e:
        print(f"gaitdrake: could not start the Rerun viewer ({e}); open {out} with `rerun {out}`",
              file=sys.stderr)

"""`gaitdrake view PATH [--out FILE.rrd] [--last N] [--png FILE.png] [--mapping FILE.toml] [--spawn]`.

PATH is a motion-capture trial (.c3d/.trc), a rollout (.npz) or a training run folder, whose
newest `reconstructions/*.npz` (by modification time, then name) are recorded side by side,
with the run's metrics.jsonl curves as training losses.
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
    p = sub.add_parser("view", help="write a Rerun recording (.rrd) of a trial, a rollout or a "
                                    "run folder's newest reconstructions")
    p.add_argument("path", type=Path, help="a .c3d/.trc trial, a rollout .npz, a run folder or a "
                                           "folder of rollout .npz files")
    p.add_argument("--out", type=Path, default=None,
                   help="output .rrd (default: the input with suffix .rrd, or RUN_DIR/view.rrd)")
    p.add_argument("--last", type=int, default=4,
                   help="run folder: how many of the newest reconstructions to record (default 4)")
    p.add_argument("--png", type=Path, default=None,
                   help="also write a stick-figure sequence of the (first) rollout to this PNG")
    p.add_argument("--mapping", type=Path, metavar="FILE.toml",
                   help="trial: TOML marker mapping (default: the protocol recognised)")
    p.add_argument("--spawn", action="store_true",
                   help="open the Rerun viewer on the written file, if it is installed")
    p.set_defaults(func=_view)


def _view(args) -> int:
    from gaitdrake.io.mocap import read_trial
    from gaitdrake.io.records import Rollout
    from gaitdrake.viz.recording import record_rollouts, record_trial, run_losses
    from gaitdrake.viz.stickfigure import stick_figure_png

    path: Path = args.path
    if not path.exists():
        raise DataError(f"{path}: no such file or folder")
    if path.is_dir():
        files = newest_reconstructions(path, args.last)
        rollouts = [Rollout.load(f) for f in files]
        out = args.out or path / "view.rrd"
        losses = run_losses(path)
        record_rollouts(out, rollouts, [f.stem for f in files], losses=losses or None)
        what = (f"{len(files)} rollout(s) from {files[0].parent}"
                + (f", {len(losses)} training curve(s)" if losses else ""))
    elif path.suffix.lower() == ".npz":
        rollouts = [Rollout.load(path)]
        out = args.out or path.with_suffix(".rrd")
        record_rollouts(out, rollouts, [path.stem])
        what = f"rollout {path.name} ({rollouts[0].u.shape[0]} steps)"
    elif path.suffix.lower() in TRIAL_SUFFIXES:
        if args.png is not None:
            raise DataError(f"{path}: --png draws rollouts; a trial has no skeleton state")
        trial = read_trial(path, **({} if args.mapping is None else {"mapping": args.mapping}))
        out = args.out or path.with_suffix(".rrd")
        record_trial(out, trial, name=path.stem)
        rollouts = []
        what = f"trial {path.name} ({trial.num_frames} frames, {len(trial.marker_names)} markers)"
    else:
        raise DataError(f"{path}: cannot view a '{path.suffix}' file; expected .c3d, .trc, .npz "
                        "or a run folder")
    print(f"wrote {out}: {what}")
    if args.png is not None:
        print(f"wrote {stick_figure_png(args.png, rollouts[0])}")
    if args.spawn:
        _spawn(out)
    return 0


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

"""Evaluation and synthesis with a trained run (gradient-free physics throughout).

    evaluate_windows(model, cfg, dataset, physics) -> per-window and per-marker RMSE (cm)
    finalize(run_dir, ...)       the end of training: metrics.json, plots, reconstructions
    evaluate_lengths / add_length_metrics   test RMSE over longer windows and whole trials
    evaluate_run(run_dir, paths) `gaitdrake evaluate`: any readable trial files
    synthesize_samples(run_dir, n, ...)  `gaitdrake synthesize`: prior samples -> .npz and C3D
    synthesize(run_dir, n, ...)  the same, raising DivergenceError if any sample diverged

RMSE of a window: sqrt(mean over valid (frame, marker) of ‖x̂ − x‖²) in cm (3-D distance),
reconstructing from the posterior mean μ; summary = mean ± sd over windows. A window whose
simulation diverges is counted (`diverged`), scored only over its frames before the divergence
(`rmse_to_divergence_cm_*`), and never raised (summary() documents every key).
"""
from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from matplotlib import colormaps
from matplotlib.figure import Figure
from torch.utils.data import Subset
from tqdm import tqdm

from gaitdrake.audit.core import audit_rollout
from gaitdrake.audit.report import write_report
from gaitdrake.body import scaling
from gaitdrake.body.skeleton import MARKERS
from gaitdrake.data.dataset import WindowDataset, prepare
from gaitdrake.errors import ConfigError, DataError, DivergenceError
from gaitdrake.io.c3d import write_c3d
from gaitdrake.io.mocap import read_batch
from gaitdrake.io.records import Trial, read_metrics
from gaitdrake.vae.loss import rmse_cm, rmse_cm_per_marker
from gaitdrake.vae.run import (DivergenceGuard, Dist, WholeTrials, collate, divergence_reason,
                               load_data, load_model, make_physics, windows)
from gaitdrake.viz.recording import record_rollouts, run_losses


@torch.no_grad()
def evaluate_windows(model, cfg, dataset, physics, *, keep: int = 0, progress: bool = False) -> dict:
    """Reconstruct every window of `dataset` from its posterior mean (batches of up to
    cfg.train.batch_size consecutive windows of equal length), each physics rollout through a
    DivergenceGuard so that a diverged window costs only its own score.

    Returns dict, in dataset order, of
      rmse_cm [N_ok] list, per_marker_cm [N_ok, M] (NaN = never measured), windows [N_ok]
        (trial index, start frame): the windows that simulated throughout;
      failed: how many windows diverged; diverged: one dict each (trial, start, frames, step =
        the failed simulator step or None when the rollout raised, reason);
      all_windows [N] (trial, start), frames [N], frames_simulated [N] (frames before any
        divergence), rmse_to_divergence_cm [N] (a diverged window scored over its frames before
        the divergence, the scaling refitted to those; None when it has none; else = rmse_cm);
      rollouts: the first `keep` reconstructions of windows that simulated, as
        gaitdrake.io.records.Rollout (physics) or dicts (baseline).
    """
    out = {"rmse_cm": [], "per_marker_cm": [], "windows": [], "failed": 0, "diverged": [],
           "all_windows": [], "frames": [], "frames_simulated": [], "rmse_to_divergence_cm": [],
           "rollouts": []}
    batches = _batches(dataset, cfg.train.batch_size)
    for items in tqdm(batches, desc="evaluate", unit="batch", disable=not progress, leave=False):
        try:
            _score(model, physics, items, keep, out)
        except DivergenceError:
            # raised outside the guard (by the model itself): window by window
            for it in items:
                try:
                    _score(model, physics, [it], keep, out)
                except DivergenceError as e:
                    _append(out, [it], [None], [None], [0], [None], [divergence_reason(e)])
    return out


def _batches(dataset, size: int) -> list[list[dict]]:
    """Consecutive items of `dataset` in batches of at most `size`, equal length within one."""
    out = []
    for i in range(len(dataset)):
        it = dataset[i]
        if out and len(out[-1]) < size and out[-1][0]["x"].shape[0] == it["x"].shape[0]:
            out[-1].append(it)
        else:
            out.append([it])
    return out


def _score(model, physics, items: list[dict], keep: int, out: dict) -> None:
    """Reconstruct one batch and append its scores (and reconstructions up to `keep`) to out;
    nothing is appended when it raises."""
    batch = collate(items)
    guard = DivergenceGuard(physics, len(items)) if physics is not None else None
    dec, _, _ = model(batch, guard if guard is not None else physics, sample=False)
    T = batch["x"].shape[1]
    step = guard.step_of if guard is not None else np.full(len(items), -1)
    ok = step < 0
    rmse = rmse_cm(batch["x"], dec.x_hat, batch["mask"]).tolist()
    per_marker = rmse_cm_per_marker(batch["x"], dec.x_hat, batch["mask"]).tolist()
    to_div = list(rmse)
    for b, r in zip(np.flatnonzero(~ok), _rmse_before(model, batch, dec, step, ~ok)):
        to_div[b] = r
    need = keep - len(out["rollouts"])
    rolls = _reconstructions(physics, batch, dec, np.flatnonzero(ok)[:max(need, 0)])
    simulated = [T if o else int(s) + 1 for o, s in zip(ok, step)]
    reasons = [None if o else guard.reason[b] for b, o in enumerate(ok)]
    _append(out, items, [r if o else None for r, o in zip(rmse, ok)],
            [p if o else None for p, o in zip(per_marker, ok)], simulated, to_div, reasons,
            [int(s) if s >= 0 else None for s in step])
    out["rollouts"] += rolls


def _append(out, items, rmse, per_marker, simulated, to_div, reasons, steps=None) -> None:
    """Append one entry per window; rmse None = diverged (its reason, its failed step)."""
    steps = steps or [None] * len(items)
    for it, r, pm, n, td, why, st in zip(items, rmse, per_marker, simulated, to_div, reasons, steps):
        where = (int(it.get("trial", -1)), int(it.get("start", -1)))
        T = int(it["x"].shape[0])
        out["all_windows"].append(where)
        out["frames"].append(T)
        out["frames_simulated"].append(n)
        out["rmse_to_divergence_cm"].append(td)
        if r is None:
            out["failed"] += 1
            out["diverged"].append({"trial": where[0], "start": where[1], "frames": T,
                                    "step": st, "reason": why})
        else:
            out["rmse_cm"].append(r)
            out["per_marker_cm"].append(pm)
            out["windows"].append(where)


def _rmse_before(model, batch, dec, step: np.ndarray, bad: np.ndarray) -> list:
    """RMSE (cm) of the `bad` windows over their frames 0..step[b] (before the divergence),
    the scaling refitted to those frames; None for a window with no valid marker there."""
    idx = np.flatnonzero(bad)
    if not idx.size:
        return []
    T = batch["x"].shape[1]
    before = torch.arange(T)[None, :] <= torch.as_tensor(step[idx])[:, None]  # [k, T]
    mask = batch["mask"][idx] & before[..., None]
    has = mask.flatten(1).any(1)
    out = [None] * len(idx)
    if has.any():
        sel = torch.as_tensor(idx)[has]
        p, fb, x, m = dec.p_WM[sel], dec.p_WFb[sel], batch["x"][sel], mask[has]
        x_hat = scaling.apply(p, fb, *model.scale(p, fb, x, m))
        for j, r in zip(np.flatnonzero(has.numpy()), rmse_cm(x, x_hat, m).tolist()):
            out[j] = r
    return out


def _reconstructions(physics, batch, dec, rows: np.ndarray) -> list:
    """Rollouts (with `measured`, markers = scaled reconstruction) of the batch rows `rows`."""
    if not len(rows):
        return []
    rows = torch.as_tensor(rows)
    measured = torch.where(batch["mask"][..., None], batch["x"], torch.nan)[rows].numpy()
    x_hat = dec.x_hat[rows].numpy()
    if dec.state is None:
        return [{"x_hat": x_hat[b], "measured": measured[b]} for b in range(len(rows))]
    # replaying the recorded torques open loop reproduces the rollout exactly (deterministic
    # step) and yields the contact forces the batched rollout did not keep
    rolls = physics.simulate(dec.state[rows, 0].numpy(), dec.u[rows].numpy())
    return [replace(r, markers=x_hat[b], measured=measured[b]) for b, r in enumerate(rolls)]


def _stats(values) -> tuple[float, float]:
    v = np.asarray([x for x in values if x is not None], float)
    return (float(v.mean()), float(v.std())) if v.size else (math.nan, math.nan)


def summary(ev: dict) -> dict:
    """Scores over windows (cm), the documented keys of `gaitdrake evaluate`:

    windows: windows evaluated; diverged: how many of them diverged in simulation;
    rmse_cm_mean / rmse_cm_sd: mean and sd over the windows that simulated throughout (NaN if
    none did); rmse_to_divergence_cm_mean / _sd: over every window, a diverged one scored over
    its frames before the divergence (what follows a divergence is no simulation, so it is left
    out rather than given an arbitrary value: read it as a lower bound beside `diverged`);
    frames_simulated_fraction: the share of all window frames simulated before a divergence;
    per_marker_rmse_cm: per-marker mean over the windows that simulated (None = never measured);
    n_windows / failed_windows: the windows that simulated / diverged (the older names).
    """
    pm = np.asarray(ev["per_marker_cm"], float).reshape(-1, len(MARKERS))
    # mean over the windows that measured each marker; NaN for a marker absent from all of them
    # (counted by hand: np.nanmean warns on stderr for a marker the trials lack)
    seen = np.isfinite(pm)
    n = seen.sum(axis=0)
    per_marker = np.where(n > 0, np.where(seen, pm, 0.0).sum(axis=0) / np.maximum(n, 1), np.nan)
    mean, sd = _stats(ev["rmse_cm"])
    mean_div, sd_div = _stats(ev["rmse_to_divergence_cm"])
    frames = sum(ev["frames"])
    return {"windows": len(ev["all_windows"]), "diverged": int(ev["failed"]),
            "rmse_cm_mean": mean, "rmse_cm_sd": sd,
            "rmse_to_divergence_cm_mean": mean_div, "rmse_to_divergence_cm_sd": sd_div,
            "frames_simulated_fraction": sum(ev["frames_simulated"]) / frames if frames else math.nan,
            "n_windows": len(ev["rmse_cm"]), "failed_windows": int(ev["failed"]),
            "per_marker_rmse_cm": {m: (None if not np.isfinite(v) else float(v))
                                   for m, v in zip(MARKERS, per_marker)}}


def finalize(run_dir: Path, model, cfg, test_set, physics, pos) -> dict:
    """Final test evaluation of a run (pos: its gaitdrake.vae.train.Position); writes
    metrics.json, loss.png, markers.png, reconstructions/, reconstructions.rrd and audit/.
    A failure of the last two is reported in metrics.json["extras"]: it must not lose the run."""
    run_dir = Path(run_dir)
    model.eval()
    ds = windows(test_set, cfg.train.eval_length, cfg, cfg.train.test_windows, cfg.seed)
    ev = evaluate_windows(model, cfg, ds, physics, keep=4, progress=True)
    s = summary(ev)
    metrics = {"test_rmse_cm_mean": s["rmse_cm_mean"], "test_rmse_cm_sd": s["rmse_cm_sd"],
               "test_windows": s["n_windows"], "test_failed_windows": s["failed_windows"],
               "test_subjects": sorted({p.subject for p in test_set}),
               "per_marker_rmse_cm": s["per_marker_rmse_cm"],
               "eval_length_frames": cfg.train.eval_length, "model": cfg.model.kind,
               "controller": cfg.model.controller if cfg.model.kind == "physics" else None,
               "best_val_rmse_cm": pos.best_val_rmse_cm,
               "budget": {"iterations": pos.iteration, "seconds": round(pos.seconds, 1),
                          "epochs": pos.global_epoch, "skipped_iterations": pos.skipped,
                          "spike_skipped_iterations": pos.spikes,
                          "rewinds": pos.rewinds, "lr_scale": pos.lr_scale,
                          "batch_size": cfg.train.batch_size,
                          "stages": [[st.length, st.epochs] for st in cfg.train.stages]}}
    rec_dir = run_dir / "reconstructions"
    rec_dir.mkdir(exist_ok=True)
    for i, r in enumerate(ev["rollouts"]):
        if isinstance(r, dict):
            np.savez_compressed(rec_dir / f"test_{i:02d}.npz", **r, dt=cfg.model.dt)
        else:
            r.save(rec_dir / f"test_{i:02d}.npz")
    plot_run(run_dir, ev["rollouts"][:1], cfg.model.dt)
    try:
        metrics["extras"] = _extras(run_dir, [r for r in ev["rollouts"] if not isinstance(r, dict)])
    except Exception as e:  # noqa: BLE001 - optional outputs must not lose a finished run
        metrics["extras"] = {"error": f"{type(e).__name__}: {e}"}
        print(f"warning: recording/audit of the reconstructions failed: {e}")
    (run_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


def _extras(run_dir: Path, rollouts: list) -> dict:
    """The Rerun recording and the physics audit of the final test reconstructions."""
    if not rollouts:
        return {}
    names = [f"test_{i:02d}" for i in range(len(rollouts))]
    record_rollouts(run_dir / "reconstructions.rrd", rollouts, names,
                    losses=run_losses(run_dir) or None)
    write_report(run_dir / "audit", [audit_rollout(r, name=n) for r, n in zip(rollouts, names)])
    return {"recording": str(run_dir / "reconstructions.rrd"), "audit": str(run_dir / "audit")}


def record_epoch(run_dir: Path, model, cfg, dataset, physics, epoch: int, n: int = 2) -> Path | None:
    """RUN_DIR/recordings/epoch_NNN.rrd: the first n validation windows reconstructed (posterior
    mean, gradient-free physics) beside their data, with the training curves so far.
    None for the kinematic baseline, which has no simulated state to record."""
    ev = evaluate_windows(model, cfg, Subset(dataset, range(min(n, len(dataset)))), physics, keep=n)
    rollouts = [r for r in ev["rollouts"] if not isinstance(r, dict)]
    if not rollouts:
        return None
    path = Path(run_dir) / "recordings" / f"epoch_{epoch:03d}.rrd"
    path.parent.mkdir(exist_ok=True)
    return record_rollouts(path, rollouts, [f"val_{i:02d}" for i in range(len(rollouts))],
                           losses=run_losses(run_dir) or None)


def plot_run(run_dir: Path, recon: list, dt: float) -> None:
    """loss.png (training loss, validation RMSE) and, with a reconstruction, markers.png."""
    recs = read_metrics(run_dir / "metrics.jsonl")[0]
    tr = [r for r in recs if r["kind"] == "train" and "loss" in r]
    va = [r for r in recs if r["kind"] == "val" and r["val_rmse_cm"] is not None]
    fig = Figure(figsize=(10, 3.5))  # no pyplot: no GUI backend, no global figure state
    ax = fig.subplots(1, 2)
    ax[0].plot([r["iteration"] for r in tr], [r["loss"] for r in tr], lw=0.8)
    ax[0].set(xlabel="iteration", ylabel="loss (−ELBO per datum + reg.)", yscale="symlog")
    ax[1].plot([r["iteration"] for r in tr], [r["rmse_cm"] for r in tr], lw=0.8, label="train (sampled z)")
    ax[1].plot([r["iteration"] for r in va], [r["val_rmse_cm"] for r in va], "o-", label="validation (μ)")
    ax[1].set(xlabel="iteration", ylabel="marker RMSE (cm)", yscale="log")
    ax[1].legend()
    fig.tight_layout()
    fig.savefig(run_dir / "loss.png", dpi=110)
    if recon:
        plot_markers(run_dir / "markers.png", recon[0], dt)


def plot_markers(path: Path, recon, dt: float) -> None:
    """Measured vs reconstructed trajectories of six markers of one window (a Rollout with
    `measured`, or the baseline's dict of x_hat and measured)."""
    x_hat = recon["x_hat"] if isinstance(recon, dict) else recon.markers
    meas = recon["measured"] if isinstance(recon, dict) else recon.measured
    t = np.arange(x_hat.shape[0]) * dt
    show = [MARKERS.index(m) for m in ("LASI", "LKNE", "LANK", "RHEE", "RTOE", "C7")]
    fig = Figure(figsize=(9, 7))
    ax = fig.subplots(3, 1, sharex=True)
    for a, axis in enumerate("xyz"):
        for j, col in zip(show, colormaps["tab10"].colors):
            ax[a].plot(t, meas[:, j, a], color=col, lw=2, alpha=0.5)
            ax[a].plot(t, x_hat[:, j, a], "--", color=col, lw=1, label=MARKERS[j] if a == 0 else None)
        ax[a].set_ylabel(f"{axis} (m)")
    ax[0].legend(ncol=6, fontsize=7, title="thick: measured, dashed: reconstructed", title_fontsize=7)
    ax[-1].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def evaluate_run(run_dir, paths: list, *, window_s: float | None = None,
                 stride_s: float | None = None, whole: bool = False, physics=None,
                 progress: bool = True, strict: bool = False) -> dict:
    """`gaitdrake evaluate`: RMSE of a trained run on the trials in `paths` (any format
    gaitdrake.io.mocap reads), resampled to the run's dt.

    Windows: by default the run's eval_length frames (shorter trials: every window as long as
    the shortest trial); window_s: round(window_s / dt) frames, trials shorter than that giving
    none; whole: each trial from its first to its last frame as one window. Consecutive windows
    start stride_s apart (default: one window length, no overlap; not with whole). Unusable
    files among `paths` are reported on stderr and skipped (strict: a DataError instead).
    Returns summary() (its keys documented there; NaN as None) plus window_frames (None with whole), dt (s),
    per_sequence: [{source, start, frames, rmse_cm (None if diverged), rmse_to_divergence_cm,
    diverged_step (None if not)}] and divergences: [{source, start, frames, step, time_s
    (simulated before the divergence), reason}]. A diverged window is counted, never raised.
    """
    model, cfg, _ = load_model(run_dir)
    trials = read_batch(paths, strict=strict).trials
    prepared = prepare(trials, dt=cfg.model.dt)
    ds, length = _evaluation_windows(prepared, cfg, paths, window_s, stride_s, whole)
    own = physics is None
    physics = make_physics(cfg, Dist()) if own else physics
    try:
        ev = evaluate_windows(model, cfg, ds, physics, progress=progress)
    finally:
        if own and physics is not None:
            physics.close()
    s = {k: _json_number(v) for k, v in summary(ev).items()}  # NaN (none simulated) -> null
    name = lambda k: prepared[k].trial.source or prepared[k].subject  # noqa: E731
    steps = {(d["trial"], d["start"]): d["step"] for d in ev["diverged"]}
    ok = dict(zip(ev["windows"], ev["rmse_cm"]))
    s["per_sequence"] = [{"source": name(k), "start": st, "frames": n, "rmse_cm": ok.get((k, st)),
                          "rmse_to_divergence_cm": td, "diverged_step": steps.get((k, st))}
                         for (k, st), n, td in zip(ev["all_windows"], ev["frames"],
                                                   ev["rmse_to_divergence_cm"])]
    s["divergences"] = [{"source": name(d["trial"]), "start": d["start"], "frames": d["frames"],
                         "step": d["step"],
                         "time_s": None if d["step"] is None else round(d["step"] * cfg.model.dt, 9),
                         "reason": d["reason"]} for d in ev["diverged"]]
    s["window_frames"], s["dt"] = length, cfg.model.dt
    return s


def _evaluation_windows(prepared, cfg, paths, window_s, stride_s, whole):
    """(dataset, window frames or None for whole trials) of evaluate_run; DataError or
    ValueError naming the option when there is nothing to evaluate."""
    dt = cfg.model.dt
    if whole:
        if window_s is not None or stride_s is not None:
            raise ValueError("--whole takes neither --window-s nor --stride-s")
        ds = WholeTrials(prepared)
        if not len(ds):
            raise DataError(f"{paths}: no trial of >= 3 frames with half of its markers valid")
        return ds, None
    if window_s is None:
        length = min(cfg.train.eval_length, min(p.num_frames for p in prepared))
        if length < 3:
            raise DataError(f"{paths}: trials are too short to evaluate ({length} frames)")
    else:
        length = int(round(window_s / dt))
        if length < 3:
            raise ValueError(f"--window-s {window_s:g}: {length} frames at the run's step of "
                             f"{dt:g} s; at least 3 are needed")
    stride = length if stride_s is None else int(round(stride_s / dt))
    if stride < 1:
        raise ValueError(f"--stride-s {stride_s:g}: less than one frame at the run's step of {dt:g} s")
    ds = WindowDataset(prepared, length, stride)
    if not len(ds):
        longest = max(p.num_frames for p in prepared) * dt
        raise DataError(f"{paths}: no window of {length * dt:g} s (the longest trial lasts "
                        f"{longest:g} s, or too few of its markers are valid); try --whole")
    return ds, length


def evaluate_lengths(model, cfg, test_set, physics, seconds=(2.0,), whole: bool = True) -> dict:
    """The test blocks of a run's metrics.json beyond eval_length: "test_<S>s" for each S in
    `seconds` (windows of round(S / dt) frames, the run's stride and test_windows cap, as the
    eval_length windows) and "test_whole" (each test trial whole); each block is {rmse_cm_mean,
    rmse_cm_sd, windows, diverged, rmse_to_divergence_cm_mean, rmse_to_divergence_cm_sd,
    frames_simulated_fraction, window_frames} as summary() defines them. Gradient-free."""
    keys = ("rmse_cm_mean", "rmse_cm_sd", "windows", "diverged", "rmse_to_divergence_cm_mean",
            "rmse_to_divergence_cm_sd", "frames_simulated_fraction")
    sets = {f"test_{sec:g}s": (windows(test_set, int(round(sec / cfg.model.dt)), cfg,
                                       cfg.train.test_windows, cfg.seed), int(round(sec / cfg.model.dt)))
            for sec in seconds}
    if whole:
        sets["test_whole"] = (WholeTrials(test_set), None)
    out = {}
    for name, (ds, frames) in sets.items():
        s = summary(evaluate_windows(model, cfg, ds, physics))
        out[name] = {k: _json_number(s[k]) for k in keys} | {"window_frames": frames}
    return out


def _json_number(v):
    return None if isinstance(v, float) and not math.isfinite(v) else v


def add_length_metrics(run_dir, seconds=(2.0,), whole: bool = True, *, data=None,
                       physics=None) -> dict:
    """evaluate_lengths on a finished run's held-out test subjects (data: its (train, val, test)
    split, default load_data of its config), merged into RUN_DIR/metrics.json. Returns the blocks."""
    model, cfg, _ = load_model(run_dir)
    test_set = (data if data is not None else load_data(cfg))[2]
    own = physics is None
    physics = make_physics(cfg, Dist()) if own else physics
    try:
        blocks = evaluate_lengths(model, cfg, test_set, physics, seconds, whole)
    finally:
        if own and physics is not None:
            physics.close()
    path = Path(run_dir) / "metrics.json"
    metrics = json.loads(path.read_text()) if path.exists() else {}
    path.write_text(json.dumps(metrics | blocks, indent=2))
    return blocks


@torch.no_grad()
def synthesize_samples(run_dir, n: int, out_dir, *, condition: dict | None = None,
                       frames: int | None = None, seed: int = 0, physics=None) -> dict:
    """`gaitdrake synthesize`: n prior samples (optionally conditioned, e.g. {"cadence": 110})
    of `frames` frames (default the run's eval_length), rolled out through the physics without
    gradients (a DivergenceGuard: one sample's divergence leaves the others as they are); each
    written as OUT/sample_XX.npz (Rollout) and OUT/sample_XX.c3d, a diverged one up to its last
    frame inside the bounds (when that leaves at least 2 frames).

    Returns {out, n, frames, dt, written, diverged, samples: [{name, frames (written, 0 if
    not), diverged, step (the simulator step that failed, None), time_s (simulated before it),
    reason (None), pelvis_z_min_m (lowest height of the pelvis origin over the written frames:
    a body fallen through the floor, which only the feet touch, reads well below the standing
    height; None if nothing written), npz, c3d (paths or None)}]}."""
    model, cfg, _ = load_model(run_dir)
    if cfg.model.kind != "physics":
        raise ConfigError(f"{run_dir}: synthesis needs a physics model (this run is {cfg.model.kind!r})")
    if n < 1:
        raise ValueError(f"--n must be >= 1, got {n}")
    frames = frames or cfg.train.eval_length
    if frames < 2:
        raise ValueError(f"--frames must be >= 2, got {frames}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    own = physics is None
    physics = make_physics(cfg, Dist()) if own else physics
    z = torch.randn(n, model.cfg.z_dim, generator=torch.Generator().manual_seed(seed))
    try:
        samples = _sample_rollouts(model, z, frames, physics, condition)
    finally:
        if own:
            physics.close()
    z = model.skeleton.layout.base_xyz_q[2]
    for s in samples:
        _write_sample(out_dir, s)
        r = s.pop("rollout")
        s["pelvis_z_min_m"] = None if r is None else float(r.x[:, z].min())
    return {"out": str(out_dir), "n": n, "frames": frames, "dt": cfg.model.dt,
            "written": sum(s["frames"] > 0 for s in samples),
            "diverged": sum(s["diverged"] for s in samples), "samples": samples}


def synthesize(run_dir, n: int, out_dir, **kw) -> list[Path]:
    """synthesize_samples, strict: the paths written (.npz, .c3d of each sample), and a
    DivergenceError naming every diverged sample and why, after the others (and the frames of
    the diverged ones before their divergence) have been written."""
    rep = synthesize_samples(run_dir, n, out_dir, **kw)
    bad = [f"{s['name']} ({s['reason']})" for s in rep["samples"] if s["diverged"]]
    if bad:
        raise DivergenceError(f"{len(bad)} of {n} samples diverged ({rep['written']} written, in "
                              f"{out_dir}, the diverged ones up to their divergence): " + "; ".join(bad))
    return [Path(s[k]) for s in rep["samples"] for k in ("npz", "c3d") if s[k]]


def _sample_rollouts(model, z, frames: int, physics, condition) -> list[dict]:
    """One dict per draw: name, diverged, step, time_s, reason and rollout (a Rollout of the
    frames before any divergence, replayed open loop for its contact forces; None if fewer
    than 2 frames, or if the replay itself diverged: then the sample is reported diverged, its
    step None)."""
    n, dt = len(z), model.cfg.dt
    guard = DivergenceGuard(physics, n)
    dec = model.sample(n, frames, guard, condition, z=z)
    x0, u = dec.state[:, 0].numpy(), dec.u.numpy()
    keep = [frames if s < 0 else int(s) + 1 for s in guard.step_of]
    out = [{"name": f"sample_{i:02d}", "diverged": bool(s >= 0), "step": int(s) if s >= 0 else None,
            "time_s": round(float(s) * dt, 9) if s >= 0 else None, "reason": guard.reason[i] or None,
            "rollout": None} for i, s in enumerate(guard.step_of)]
    for length in sorted(set(keep)):
        rows = [i for i in range(n) if keep[i] == length]
        if length < 2:
            continue
        try:
            rolls = dict(zip(rows, physics.simulate(x0[rows], u[rows, :length - 1])))
        except DivergenceError:  # find which: one by one
            rolls = {}
            for i in rows:
                try:
                    rolls[i] = physics.simulate(x0[i:i + 1], u[i:i + 1, :length - 1])[0]
                except DivergenceError as e:
                    out[i].update(diverged=True, reason=divergence_reason(e))
        for i, r in rolls.items():
            out[i]["rollout"] = r
    return out


def _write_sample(out_dir: Path, s: dict) -> None:
    """Write one sample's Rollout (.npz) and markers (.c3d); fills s's frames, npz and c3d."""
    r = s["rollout"]
    s.update(frames=0, npz=None, c3d=None)
    if r is None:
        return
    p = r.save(out_dir / f"{s['name']}.npz")
    trial = Trial(marker_names=MARKERS, p_WM=r.markers, mask=np.ones(r.markers.shape[:2], bool),
                  rate_hz=1.0 / r.dt, height_m=r.height_m, mass_kg=r.mass_kg,
                  subject=s["name"], source=str(p))
    s.update(frames=int(r.x.shape[0]), npz=str(p),
             c3d=str(write_c3d(out_dir / f"{s['name']}.c3d", trial)))

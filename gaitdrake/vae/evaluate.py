"""Evaluation and synthesis with a trained run (gradient-free physics throughout).

    evaluate_windows(model, cfg, dataset, physics) -> per-window and per-marker RMSE (cm)
    finalize(run_dir, ...)       the end of training: metrics.json, plots, reconstructions
    evaluate_run(run_dir, paths) `gaitdrake evaluate`: any readable trial files
    synthesize(run_dir, n, ...)  `gaitdrake synthesize`: prior samples -> .npz Rollouts and C3D

RMSE of a window: sqrt(mean over valid (frame, marker) of ‖x̂ − x‖²) in cm (3-D distance),
reconstructing from the posterior mean μ; summary = mean ± sd over windows.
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
from gaitdrake.body.skeleton import MARKERS
from gaitdrake.data.dataset import WindowDataset, prepare
from gaitdrake.errors import ConfigError, DataError, DivergenceError
from gaitdrake.io.c3d import write_c3d
from gaitdrake.io.mocap import read_trials
from gaitdrake.io.records import Trial, read_metrics
from gaitdrake.vae.loss import rmse_cm, rmse_cm_per_marker
from gaitdrake.vae.run import Dist, collate, load_model, make_physics, windows
from gaitdrake.viz.recording import record_rollouts, run_losses


@torch.no_grad()
def evaluate_windows(model, cfg, dataset, physics, *, keep: int = 0, progress: bool = False) -> dict:
    """Reconstruct every window of `dataset` from its posterior mean.

    Returns dict(rmse_cm [N] list, per_marker_cm [N, M] list (NaN = never measured), windows
    [N] (trial index, start frame), failed (windows whose simulation diverged), rollouts: the
    first `keep` reconstructions as gaitdrake.io.records.Rollout (physics) or dicts (baseline)).
    """
    B = cfg.train.batch_size
    out = {"rmse_cm": [], "per_marker_cm": [], "windows": [], "failed": 0, "rollouts": []}
    starts = range(0, len(dataset), B)
    for k in tqdm(starts, desc="evaluate", unit="batch", disable=not progress, leave=False):
        items = [dataset[i] for i in range(k, min(k + B, len(dataset)))]
        try:
            _score(model, physics, collate(items), items, keep, out)
        except DivergenceError:
            # one diverged window must not take its batch-mates' scores with it: one by one
            for it in items:
                try:
                    _score(model, physics, collate([it]), [it], keep, out)
                except DivergenceError:
                    out["failed"] += 1
    return out


def _score(model, physics, batch, items, keep: int, out: dict) -> None:
    """Reconstruct one batch and append its scores (and reconstructions up to `keep`) to out;
    nothing is appended when it raises."""
    dec, _, _ = model(batch, physics, sample=False)
    need = keep - len(out["rollouts"])
    rolls = _reconstructions(model, physics, batch, dec, need) if need > 0 else []
    out["rmse_cm"] += rmse_cm(batch["x"], dec.x_hat, batch["mask"]).tolist()
    out["per_marker_cm"] += rmse_cm_per_marker(batch["x"], dec.x_hat, batch["mask"]).tolist()
    out["windows"] += [(int(it.get("trial", -1)), int(it.get("start", -1))) for it in items]
    out["rollouts"] += rolls


def _reconstructions(model, physics, batch, dec, n: int) -> list:
    """Rollouts (with `measured`, markers = scaled reconstruction) of the first n windows."""
    n = min(n, dec.x_hat.shape[0])
    measured = torch.where(batch["mask"][..., None], batch["x"], torch.nan)[:n].numpy()
    if dec.state is None:
        return [{"x_hat": dec.x_hat[b].numpy(), "measured": measured[b]} for b in range(n)]
    # replaying the recorded torques open loop reproduces the rollout exactly (deterministic
    # step) and yields the contact forces the batched rollout did not keep
    rolls = physics.simulate(dec.state[:n, 0].numpy(), dec.u[:n].numpy())
    return [replace(r, markers=dec.x_hat[b].numpy(), measured=measured[b])
            for b, r in enumerate(rolls)]


def summary(ev: dict) -> dict:
    """mean ± sd over windows and the per-marker mean (cm)."""
    r = np.asarray(ev["rmse_cm"], float)
    pm = np.asarray(ev["per_marker_cm"], float).reshape(-1, len(MARKERS))
    with np.errstate(all="ignore"):
        per_marker = np.nanmean(pm, axis=0) if len(pm) else np.full(len(MARKERS), np.nan)
    return {"rmse_cm_mean": float(r.mean()) if r.size else math.nan,
            "rmse_cm_sd": float(r.std()) if r.size else math.nan,
            "n_windows": int(r.size), "failed_windows": int(ev["failed"]),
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


def evaluate_run(run_dir, paths: list, *, physics=None, progress: bool = True) -> dict:
    """`gaitdrake evaluate`: RMSE of a trained run on the trials in `paths` (any format
    gaitdrake.io.mocap reads). Windows of the run's eval_length frames (shorter trials: one window
    of their own length). Returns summary() plus per_sequence: [{source, start, rmse_cm}]."""
    model, cfg, _ = load_model(run_dir)
    trials = [t for p in paths for t in read_trials(p)]
    prepared = prepare(trials, dt=cfg.model.dt)
    length = min(cfg.train.eval_length, min(p.num_frames for p in prepared))
    if length < 3:
        raise DataError(f"{paths}: trials are too short to evaluate ({length} frames)")
    ds = WindowDataset(prepared, length, length)
    own = physics is None
    physics = make_physics(cfg, Dist()) if own else physics
    try:
        ev = evaluate_windows(model, cfg, ds, physics, progress=progress)
    finally:
        if own and physics is not None:
            physics.close()
    s = summary(ev)
    s["per_sequence"] = [{"source": prepared[k].trial.source or prepared[k].subject, "start": st,
                          "rmse_cm": r} for (k, st), r in zip(ev["windows"], ev["rmse_cm"])]
    s["window_frames"] = length
    return s


@torch.no_grad()
def synthesize(run_dir, n: int, out_dir, *, condition: dict | None = None, frames: int | None = None,
               seed: int = 0, physics=None) -> list[Path]:
    """`gaitdrake synthesize`: n prior samples (optionally conditioned, e.g. {"cadence": 110})
    of `frames` frames (default the run's eval_length) rolled out through the physics without
    gradients; each written as OUT/sample_XX.npz (Rollout) and OUT/sample_XX.c3d. Returns paths.
    A sample whose simulation diverges is not written: the others are, and then a
    DivergenceError names every diverged sample and where it left the bounds."""
    model, cfg, _ = load_model(run_dir)
    if cfg.model.kind != "physics":
        raise ConfigError(f"{run_dir}: synthesis needs a physics model (this run is {cfg.model.kind!r})")
    if n < 1:
        raise ValueError(f"--n must be >= 1, got {n}")
    frames = frames or cfg.train.eval_length
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    own = physics is None
    physics = make_physics(cfg, Dist()) if own else physics
    z = torch.randn(n, model.cfg.z_dim, generator=torch.Generator().manual_seed(seed))
    rolls, failed = {}, []
    try:
        try:
            rolls = dict(enumerate(_sample_rollouts(model, z, frames, physics, condition)))
        except DivergenceError:  # find which: one by one, from the same draws
            for i in range(n):
                try:
                    rolls[i] = _sample_rollouts(model, z[i:i + 1], frames, physics, condition)[0]
                except DivergenceError as e:
                    failed.append(f"sample_{i:02d} ({str(e).replace('batch element 0: ', '')})")
    finally:
        if own:
            physics.close()
    paths = []
    for i, r in rolls.items():
        p = r.save(out_dir / f"sample_{i:02d}.npz")
        trial = Trial(marker_names=MARKERS, p_WM=r.markers, mask=np.ones(r.markers.shape[:2], bool),
                      rate_hz=1.0 / r.dt, height_m=r.height_m, mass_kg=r.mass_kg,
                      subject=f"sample_{i:02d}", source=str(p))
        paths += [p, Path(write_c3d(out_dir / f"sample_{i:02d}.c3d", trial))]
    if failed:
        raise DivergenceError(f"{len(failed)} of {n} samples diverged and were not written "
                              f"({len(rolls)} were, in {out_dir}): " + "; ".join(failed))
    return paths


def _sample_rollouts(model, z, frames: int, physics, condition):
    dec = model.sample(len(z), frames, physics, condition, z=z)
    return physics.simulate(dec.state[:, 0].numpy(), dec.u.numpy())

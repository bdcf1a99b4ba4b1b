"""Physics audit study: physics-VAE samples vs kinematic-baseline samples vs the data, one table.

Every gait goes through the same marker route (IK on the subject-scaled skeleton, then the
friction-cone contact QP, `gaitdrake.audit.core.audit_trial`), so the three are compared on equal terms;
the physics samples are also audited with their simulator's own contact forces
(`audit_rollout`), whose residual is ~0 by construction (a check of the pipeline).

Run (two trained run folders, e.g. from `gaitdrake train`):
    .venv/bin/python studies/physics_audit.py --physics runs/demo --baseline runs/baseline \
        [--n 8] [--frames 200] [--data FILE.c3d ...] --out runs/physics_audit
Without --data, the data rows are the physics run's held-out test trials (its own data config).
Writes OUT/table.md, OUT/results.json and OUT/report/ (gaitdrake audit report with plots and
OpenSim exports of every gait).
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from gaitdrake.audit.core import audit_rollout, audit_trial
from gaitdrake.audit.report import write_report
from gaitdrake.body.skeleton import MARKERS
from gaitdrake.io.mocap import read_trial
from gaitdrake.io.records import ForcePlates, Rollout, Trial
from gaitdrake.vae.evaluate import synthesize
from gaitdrake.vae.run import load_data, load_model

COLUMNS = ("residual_force_peak_n", "residual_force_rms_n", "residual_moment_peak_nm",
           "penetration_max_mm", "floating_max_mm", "foot_skate_mm_per_frame",
           "foot_skate_pct_contact", "friction_cone_violation", "joint_limit_violation_deg_s",
           "peak_vgrf_bw", "ik_marker_rmse_cm")


def crop(trial, frames: int):
    """The first `frames` frames of a Trial (force plates cut to the same duration)."""
    plates = trial.force_plates
    if plates is not None:
        n = int(round(frames / trial.rate_hz * plates.rate_hz))
        plates = ForcePlates(grf=plates.grf[:, :n], cop=plates.cop[:, :n],
                             free_moment=plates.free_moment[:, :n], rate_hz=plates.rate_hz)
    interp = None if trial.interpolated is None else trial.interpolated[:frames]
    return replace(trial, p_WM=trial.p_WM[:frames], mask=trial.mask[:frames], interpolated=interp,
                   force_plates=plates, events=tuple(e for e in trial.events
                                                     if e.time_s <= (frames - 1) / trial.rate_hz))


def marker_trial(p_WM: np.ndarray, rate_hz: float, height_m: float, mass_kg: float, name: str):
    """A Trial of model markers p_WM [T, 20, 3] (m)."""
    mask = np.isfinite(p_WM).all(axis=-1)
    return Trial(marker_names=MARKERS, p_WM=np.where(mask[..., None], p_WM, np.nan), mask=mask,
                 rate_hz=rate_hz, height_m=height_m, mass_kg=mass_kg, source=name)


def default_condition(cfg) -> dict | None:
    """The population mean of each conditioning variable (e.g. cadence), or None."""
    if not cfg.model.condition:
        return None
    return dict(zip(cfg.model.condition, cfg.model.condition_mean))


def physics_samples(run, n, frames, seed, out):
    paths = synthesize(run, n, out, frames=frames, seed=seed,
                       condition=default_condition(_cfg(run)))
    return [Rollout.load(p) for p in paths if p.suffix == ".npz"]


def baseline_samples(run, n, frames, seed):
    """n prior samples of the kinematic baseline: [n, frames, 20, 3] (m), dt (s), cfg."""
    model, cfg, _ = load_model(run)
    if cfg.model.kind != "kinematic":
        raise SystemExit(f"{run}: --baseline needs a kinematic run (this one is {cfg.model.kind!r})")
    with torch.no_grad():
        dec = model.sample(n, frames, None, default_condition(cfg),
                           generator=torch.Generator().manual_seed(seed))
    return dec.p_WM.double().numpy(), cfg.model.dt, cfg


def _cfg(run):
    return load_model(run)[1]


def data_trials(files, physics_run, n, frames):
    if files:
        trials = [read_trial(f) for f in files]
    else:
        trials = [p.trial for p in load_data(_cfg(physics_run))[2]]
    return [crop(t, frames) for t in trials[:n]]


def table(groups: dict[str, list]) -> tuple[str, dict]:
    """Markdown table of medians [min-max] per group, and the same as a dict."""
    head = "| gait | n | overall pass / warn / fail | " + " | ".join(COLUMNS) + " |"
    lines = [head, "|---|---|---|" + "---|" * len(COLUMNS)]
    summary = {}
    for name, results in groups.items():
        if not results:
            continue
        overall = [r.verdicts["overall"] for r in results]
        row = {"n": len(results), "overall": {k: overall.count(k) for k in ("pass", "warn", "fail")}}
        cells = []
        for c in COLUMNS:
            vals = np.array([r.metrics[c] for r in results if r.metrics.get(c) is not None], float)
            if vals.size == 0:
                row[c] = None
                cells.append("—")
                continue
            row[c] = {"median": float(np.median(vals)), "min": float(vals.min()), "max": float(vals.max())}
            cells.append(f"{np.median(vals):.3g} [{vals.min():.3g}–{vals.max():.3g}]")
        summary[name] = row
        o = row["overall"]
        lines.append(f"| {name} | {len(results)} | {o['pass']} / {o['warn']} / {o['fail']} | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines), summary


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--physics", type=Path, required=True, help="trained physics-VAE run folder")
    ap.add_argument("--baseline", type=Path, required=True, help="trained kinematic-baseline run folder")
    ap.add_argument("--n", type=int, default=8, help="samples per model and data trials")
    ap.add_argument("--frames", type=int, default=200, help="frames per sample (5 ms each)")
    ap.add_argument("--data", type=Path, nargs="*", default=(), help="data files (.c3d/.trc)")
    ap.add_argument("--mu", type=float, default=0.8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("runs/physics_audit"))
    args = ap.parse_args(argv)

    args.out.mkdir(parents=True, exist_ok=True)
    rolls = physics_samples(args.physics, args.n, args.frames, args.seed, args.out / "physics_samples")
    groups = {"physics VAE, simulator forces": [], "physics VAE, markers": [],
              "kinematic baseline, markers": [], "data, markers": []}
    for i, r in enumerate(rolls):
        groups["physics VAE, simulator forces"].append(audit_rollout(r, mu=args.mu, name=f"physics_{i:02d}_sim"))
        t = marker_trial(r.markers, 1.0 / r.dt, r.height_m, r.mass_kg, f"physics_{i:02d}")
        groups["physics VAE, markers"].append(audit_trial(t, mu=args.mu, name=f"physics_{i:02d}_markers"))
    p, dt, bcfg = baseline_samples(args.baseline, args.n, args.frames, args.seed)
    for i in range(p.shape[0]):
        t = marker_trial(p[i], 1.0 / dt, bcfg.model.height_m, bcfg.model.mass_kg, f"baseline_{i:02d}")
        groups["kinematic baseline, markers"].append(audit_trial(t, mu=args.mu, name=f"baseline_{i:02d}"))
    for i, t in enumerate(data_trials(args.data, args.physics, args.n, args.frames)):
        groups["data, markers"].append(audit_trial(t, mu=args.mu, name=f"data_{i:02d}_{Path(t.source).stem}"))
    md, summary = table(groups)
    text = ("# Physics audit: physics VAE vs kinematic baseline vs data\n\n"
            f"{args.n} samples per model of {args.frames} frames (seed {args.seed}), mu = {args.mu}; "
            "cells: median [min–max]; thresholds and sources in report/report.md.\n\n" + md + "\n")
    (args.out / "table.md").write_text(text)
    (args.out / "results.json").write_text(json.dumps(
        {"summary": summary, "per_gait": {g: [r.to_json() for r in rs] for g, rs in groups.items()}},
        indent=2))
    write_report(args.out / "report", [r for rs in groups.values() for r in rs])
    print(text)
    print(f"wrote {args.out}/table.md, results.json, report/report.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())

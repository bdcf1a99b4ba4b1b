"""The seed's reconstruction table on the built-in corpus with held-out subjects: test marker
RMSE mean ± sd (cm) of the physics VAE (PD and plain-MLP controllers) and the kinematic baseline,
all trained by the same code on the same budget.

    python studies/reconstruction.py --config studies/configs/reconstruction.toml --out runs/reconstruction

The config is a run config (gaitdrake.vae.config; usually `base = "demo.toml"` and a few keys)
plus [[study.variants]], each with a `name` and table overrides (e.g. model = {kind =
"kinematic"}). Writes OUT/<variant>/ (a full run folder each), OUT/results.md (the table, with
the training budget) and OUT/reconstruction.png. With --track-windows K, the first K test
windows are also fitted by trajectory optimisation (gaitdrake.track.shooting), the lower bound
of the physics VAE's error: the amortisation gap goes into results.md and
OUT/amortisation_gap.json.
"""
from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np
import torch
from matplotlib.figure import Figure
from torch.utils.data import Subset

from gaitdrake.body.skeleton import MARKERS
from gaitdrake.errors import ConfigError
from gaitdrake.track.shooting import TrackConfig, track_markers
from gaitdrake.vae import config
from gaitdrake.vae.evaluate import evaluate_windows
from gaitdrake.vae.run import Dist, load_data, load_model, make_physics, windows
from gaitdrake.vae.train import train


def variants(path: Path) -> list[tuple[str, object]]:
    """[(name, RunConfig)] of a study config file: its run config (bases merged) with each
    [[study.variants]] table merged over it."""
    doc = config.read(path)
    items = doc.tables.get("study", {}).get("variants", [])
    if not items:
        raise ConfigError(f"{path}: no [[study.variants]]")
    out = []
    for v in items:
        v = dict(v)
        name = v.pop("name", None)
        if not name:
            raise ConfigError(f"{path}: every [[study.variants]] needs a name")
        out.append((name, doc.config(overrides=v, ignore=("study",))))
    return out


def slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_")


def amortisation_gap(run_dir: Path, k: int) -> dict:
    """RMSE (cm) of the trained VAE (posterior mean) and of trajectory optimisation
    (gaitdrake.track.shooting.track_markers) on the same first k test windows of the run's data."""
    model, cfg, _ = load_model(run_dir)
    test = load_data(cfg)[2]
    ds = windows(test, cfg.train.eval_length, cfg, k, cfg.seed)
    out = {"vae_rmse_cm": [], "track_rmse_cm": [], "track_seconds": []}
    with make_physics(cfg, Dist()) as ph:  # the run's own subject and time step
        for i in range(min(k, len(ds))):
            out["vae_rmse_cm"] += evaluate_windows(model, cfg, Subset(ds, [i]), ph)["rmse_cm"]
            item = ds[i]
            mask = item["mask"].numpy()
            x = torch.where(item["mask"][..., None], item["x"], torch.nan).numpy()
            res = track_markers(x, mask, MARKERS, physics=ph)
            out["track_rmse_cm"].append(100 * res.marker_rmse_m)
            out["track_seconds"].append(res.seconds)
            print(f"window {i}: VAE {out['vae_rmse_cm'][-1]:.2f} cm, tracking "
                  f"{out['track_rmse_cm'][-1]:.2f} cm in {res.seconds:.0f} s")
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", type=Path, default=Path(__file__).parent / "configs" / "reconstruction.toml")
    p.add_argument("--out", type=Path, default=Path("runs/reconstruction"))
    p.add_argument("--only", nargs="*", help="run only these variants (names)")
    p.add_argument("--track-windows", type=int, default=0, metavar="K",
                   help="also track the first K test windows by trajectory optimisation "
                        "(gaitdrake.track.shooting; minutes per window) and report the amortisation gap")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    chosen = [(n, c) for n, c in variants(args.config) if not args.only or n in args.only]
    rows = [(name, cfg, train_or_reuse(name, cfg, args.out / slug(name))) for name, cfg in chosen]
    lines = table_lines(rows)
    physics_rows = [name for name, cfg, _ in rows if cfg.model.kind == "physics"]
    if args.track_windows > 0 and physics_rows:
        lines += gap_lines(args.out, physics_rows[0], args.track_windows)
    (args.out / "results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    if rows:
        plot(args.out / "reconstruction.png", rows)
    print(f"wrote {args.out}/results.md and reconstruction.png")
    return 0


def train_or_reuse(name: str, cfg, run_dir: Path) -> dict:
    """The final metrics of the variant's run: read back if it finished before, else trained
    (resumed if it was interrupted)."""
    if (run_dir / "metrics.json").exists():
        print(f"{name}: done before, reusing {run_dir}/metrics.json")
        return json.loads((run_dir / "metrics.json").read_text())
    resume = (run_dir / "checkpoint.pt").exists()
    print(f"== {name} ({'resuming' if resume else 'training'}) -> {run_dir}")
    return train(cfg, run_dir, resume=resume)


def table_lines(rows) -> list[str]:
    """results.md: the table of test RMSE and budget, one row per variant."""
    lines = ["# Reconstruction on held-out subjects (built-in synthetic corpus)", "",
             "Test marker RMSE over windows of the test subjects, reconstructed from the posterior "
             "mean (3-D distance, cm). Reference: Takeishi & Kalousis 2021 report 1.94 ± 0.36 cm "
             "on Lencioni et al. data (different data; not comparable number for number).", "",
             "| model | test RMSE (cm) | windows | best val RMSE (cm) | iterations | seconds | batch | curriculum (frames × epochs) |",
             "|---|---|---|---|---|---|---|---|"]
    for name, cfg, m in rows:
        b = m["budget"]
        cur = ", ".join(f"{L}×{e}" for L, e in b["stages"])
        lines.append(f"| {name} | {m['test_rmse_cm_mean']:.2f} ± {m['test_rmse_cm_sd']:.2f} | "
                     f"{m['test_windows']} | {m['best_val_rmse_cm']:.2f} | {b['iterations']} | "
                     f"{b['seconds']:.0f} | {b['batch_size']} | {cur} |")
    frames = rows[0][2]["eval_length_frames"] if rows else 0
    dt_ms = rows[0][1].model.dt * 1e3 if rows else float("nan")
    return lines + ["", f"Windows of {frames} frames of {dt_ms:g} ms ({frames * dt_ms / 1e3:g} s). "
                    "Budget = what each run used (2 shared CPU cores); a run stops at the end of its "
                    "curriculum or after the epoch in which `train.budget_seconds` is exceeded."]


def gap_lines(out: Path, name: str, k: int) -> list[str]:
    """results.md lines on the amortisation gap of variant `name` (tracked once, then reused
    from OUT/amortisation_gap.json while the run, k and the tracker's configuration match)."""
    gap_path = out / "amortisation_gap.json"
    gap = json.loads(gap_path.read_text()) if gap_path.exists() else None
    key = {"run": slug(name), "k": k, "tracker": repr(TrackConfig())}
    if gap is not None and all(gap.get(f) == v for f, v in key.items()):
        print(f"amortisation gap: done before, reusing {gap_path} (delete it to re-track)")
    else:
        gap = {**key, **amortisation_gap(out / slug(name), k)}
        gap_path.write_text(json.dumps(gap, indent=2))
    return ["", f"Amortisation gap ({name}, first {len(gap['vae_rmse_cm'])} test windows): "
            f"VAE {np.mean(gap['vae_rmse_cm']):.2f} cm vs per-window trajectory "
            f"optimisation {np.mean(gap['track_rmse_cm']):.2f} cm "
            f"({np.mean(gap['track_seconds']):.0f} s per window; gaitdrake.track.shooting defaults)."]


def plot(path: Path, rows) -> None:
    """Test RMSE per variant (bars) and per marker (lines)."""
    fig = Figure(figsize=(11, 4))
    ax = fig.subplots(1, 2)
    names = [r[0] for r in rows]
    ax[0].bar([n.replace(", ", ",\n") for n in names], [r[2]["test_rmse_cm_mean"] for r in rows],
              yerr=[r[2]["test_rmse_cm_sd"] for r in rows], capsize=4)
    ax[0].set(ylabel="test marker RMSE (cm)")
    for name, _, m in rows:
        pm = m["per_marker_rmse_cm"]
        ax[1].plot(list(pm), [v if v is not None else float("nan") for v in pm.values()], "o-", label=name)
    ax[1].set(ylabel="RMSE per marker (cm)")
    ax[1].tick_params(axis="x", rotation=90)
    ax[1].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    sys.exit(main())

"""The seed's reconstruction table on the built-in corpus with held-out subjects: test marker
RMSE mean ± sd (cm) of the physics VAE (PD and plain-MLP controllers) and the kinematic baseline,
all trained by the same code on the same budget.

    python studies/reconstruction.py --config studies/configs/reconstruction.toml --out runs/reconstruction

The config is a run config (gaitdrake.vae.config tables) plus [[study.variants]], each with a `name`
and table overrides (e.g. model = {kind = "kinematic"}). Writes OUT/<variant>/ (a full run
folder each), OUT/results.md (the table, with the training budget) and OUT/reconstruction.png.
With --track-windows K, the first K test windows are also fitted by trajectory optimisation
(gaitdrake.track.shooting), the lower bound of the physics VAE's error: the amortisation gap goes into
results.md and OUT/amortisation_gap.json. With --warm-start K, each physics variant is also
trained warm-started (gaitdrake.vae.warmstart: K training windows tracked, their torques imitated),
and results.md compares the two: seconds (tracking and imitation included) and iterations to
reach the cold run's best validation RMSE, and OUT/warm_start.png plots validation RMSE against
wall time.
"""
from __future__ import annotations

import argparse
import copy
import json
import re
import sys
import tomllib
from pathlib import Path

import numpy as np


def merge(base: dict, over: dict) -> dict:
    """Deep merge of TOML tables (over wins)."""
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def variants(path: Path) -> list[tuple[str, object]]:
    """[(name, RunConfig)] of a study config file. `[study] base = "FILE.toml"` (relative to
    the study config) starts every variant from that run config, the file's own tables over it."""
    from gaitdrake.vae import config
    from gaitdrake.errors import ConfigError

    d = tomllib.loads(path.read_text())
    study = d.pop("study", {})
    if "base" in study:
        base = path.parent / study["base"]
        if not base.is_file():
            raise ConfigError(f"{path}: study.base = {study['base']!r}: no file {base}")
        d = merge(tomllib.loads(base.read_text()), d)
    items = study.get("variants", [])
    if not items:
        raise ConfigError(f"{path}: no [[study.variants]]")
    out = []
    for v in items:
        v = dict(v)
        name = v.pop("name", None)
        if not name:
            raise ConfigError(f"{path}: every [[study.variants]] needs a name")
        out.append((name, config.from_dict(merge(d, v))))
    return out


def with_warm_start(items, k: int, cache_dir: str):
    """A warm-started copy of each physics variant (k tracked windows, cached in cache_dir),
    placed after it."""
    import dataclasses

    out = []
    for name, cfg in items:
        out.append((name, cfg))
        if k > 0 and cfg.model.kind == "physics" and not cfg.warm_start.windows:
            ws = dataclasses.replace(cfg.warm_start, windows=k, cache_dir=cache_dir)
            out.append((f"{name}, warm start ({k} tracked windows)",
                        dataclasses.replace(cfg, warm_start=ws)))
    return out


def val_curve(recs: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(seconds, iterations, val RMSE cm) of each validation among metrics.jsonl rows."""
    val = [r for r in recs if r.get("kind") == "val"]
    return (np.array([r["seconds"] for r in val]), np.array([r["iteration"] for r in val]),
            np.array([np.nan if r["val_rmse_cm"] is None else r["val_rmse_cm"] for r in val], float))


def first_reaching(curve, target: float):
    """(seconds, iteration) of the first validation at or below target, or (None, None)."""
    sec, it, rmse = curve
    hit = np.nonzero(rmse <= target + 1e-12)[0]
    return (float(sec[hit[0]]), int(it[hit[0]])) if len(hit) else (None, None)


def warm_start_lines(out: Path, rows) -> list[str]:
    """results.md lines comparing each warm-started run with its cold twin, and the plot."""
    import matplotlib.pyplot as plt

    from gaitdrake.io.records import read_metrics

    pairs = [(c, w) for c in rows for w in rows if w[0].startswith(c[0] + ", warm start")]
    if not pairs:
        return []
    lines = ["", "## Warm start by imitating tracked torques (gaitdrake.vae.warmstart)", "",
             "| run | warm start s (tracking + imitation) | tracked RMSE (cm) | val RMSE after "
             "imitation (cm) | val RMSE after epoch 1 (cm) | best val RMSE (cm) | test RMSE (cm) | "
             "s to reach the cold best | iterations to reach it |",
             "|---|---|---|---|---|---|---|---|---|"]
    fig, ax = plt.subplots(figsize=(7, 4))
    for cold, warm in pairs:
        target = cold[2]["best_val_rmse_cm"]
        for name, _, m in (cold, warm):
            run_dir = out / slug(name)
            recs = read_metrics(run_dir / "metrics.jsonl")[0]
            curve = val_curve(recs)
            ws = next((r for r in recs if r.get("kind") == "warm_start"), None)
            if ws and ws["track_cached"]:  # the run read its tracking from the cache: count it
                curve = (curve[0] + ws["track_seconds"],) + curve[1:]
            sec, it = first_reaching(curve, target)
            ws_cells = ("— | — | —" if ws is None else
                        f"{ws['track_seconds'] + ws['imitation_seconds']:.0f} ({ws['track_seconds']:.0f} + "
                        f"{ws['imitation_seconds']:.0f}) | {ws['track_rmse_cm_mean']:.2f} | "
                        f"{ws.get('val_rmse_cm_after_imitation', float('nan')):.2f}")
            lines.append(f"| {name} | {ws_cells} | {curve[2][0]:.2f} | {m['best_val_rmse_cm']:.2f} | "
                         f"{m['test_rmse_cm_mean']:.2f} ± {m['test_rmse_cm_sd']:.2f} | "
                         f"{'—' if sec is None else f'{sec:.0f}'} | {'—' if it is None else it} |")
            ax.plot(curve[0], curve[2], "o-", label=name)
    ax.set(xlabel="wall time incl. warm start (s)", ylabel="validation RMSE (cm)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "warm_start.png", dpi=110)
    return lines + ["", "The cold run's best validation RMSE is the target; seconds count from "
                    "the start of the run, the warm start's tracking and imitation included. "
                    "Plot: warm_start.png."]


def slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_")


def amortisation_gap(run_dir: Path, k: int) -> dict:
    """RMSE (cm) of the trained VAE (posterior mean) and of trajectory optimisation
    (gaitdrake.track.shooting.track_markers) on the same first k test windows of the run's data."""
    import torch
    from torch.utils.data import Subset

    from gaitdrake.vae.evaluate import evaluate_windows
    from gaitdrake.body.skeleton import MARKERS
    from gaitdrake.track.shooting import track_markers
    from gaitdrake.vae.train import Dist, load_data, load_model, make_physics, windows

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
    p.add_argument("--warm-start", type=int, default=0, metavar="K",
                   help="also train each physics variant warm-started from K tracked training "
                        "windows (gaitdrake.vae.warmstart) and compare training time")
    args = p.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gaitdrake.vae.train import train

    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    chosen = [(n, c) for n, c in variants(args.config) if not args.only or n in args.only]
    for name, cfg in with_warm_start(chosen, args.warm_start,
                                     str(args.out / "warm_start_cache")):
        run_dir = args.out / slug(name)
        if (run_dir / "metrics.json").exists():
            m = json.loads((run_dir / "metrics.json").read_text())
            print(f"{name}: done before, reusing {run_dir}/metrics.json")
        else:
            resume = (run_dir / "checkpoint.pt").exists()
            print(f"== {name} ({'resuming' if resume else 'training'}) -> {run_dir}")
            m = train(cfg, run_dir, resume=resume)
        rows.append((name, cfg, m))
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
    lines += ["", f"Windows of {frames} frames of {dt_ms:g} ms ({frames * dt_ms / 1e3:g} s). "
              "Budget = what each run used (2 shared CPU cores); a run stops at the end of its "
              "curriculum or after the epoch in which `train.budget_seconds` is exceeded."]
    physics_rows = [(name, cfg) for name, cfg, _ in rows if cfg.model.kind == "physics"]
    if args.track_windows > 0 and physics_rows:
        name, _ = physics_rows[0]
        from gaitdrake.track.shooting import TrackConfig

        gap_path = args.out / "amortisation_gap.json"
        gap = json.loads(gap_path.read_text()) if gap_path.exists() else None
        key = {"run": slug(name), "k": args.track_windows, "tracker": repr(TrackConfig())}
        if gap is not None and all(gap.get(f) == v for f, v in key.items()):
            print(f"amortisation gap: done before, reusing {gap_path} (delete it to re-track)")
        else:  # the key includes the tracker's configuration, as the warm start's cache does
            gap = {**key, **amortisation_gap(args.out / slug(name), args.track_windows)}
            gap_path.write_text(json.dumps(gap, indent=2))
        lines += ["", f"Amortisation gap ({name}, first {len(gap['vae_rmse_cm'])} test windows): "
                  f"VAE {np.mean(gap['vae_rmse_cm']):.2f} cm vs per-window trajectory "
                  f"optimisation {np.mean(gap['track_rmse_cm']):.2f} cm "
                  f"({np.mean(gap['track_seconds']):.0f} s per window; gaitdrake.track.shooting defaults)."]
    lines += warm_start_lines(args.out, rows)
    (args.out / "results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    if rows:
        fig, ax = plt.subplots(1, 2, figsize=(11, 4))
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
        fig.savefig(args.out / "reconstruction.png", dpi=110)
    print(f"wrote {args.out}/results.md and reconstruction.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())

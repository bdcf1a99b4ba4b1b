"""Style transfer with cadence as the condition: train a cadence-conditioned physics VAE, then
decode test windows (their own z = μ) with the cadence changed to each requested value, simulate,
and measure the cadence of the simulated gait from its foot strikes.

    python studies/style_transfer.py --config studies/configs/style_transfer.toml --out runs/style_transfer

Foot strike: a foot's total normal contact force rising above 2 % body weight after at least
0.1 s without contact (gaps < 30 ms bridged: touchdown chatter is not a step) and reaching 10 %
(simulation contact forces, not markers). Cadence = 60 (n − 1) /
(t_n − t_1) over the n strikes of both feet (steps/min); windows with fewer than two strikes
have no measurable cadence and are counted separately. Writes OUT/run/ (the training run),
OUT/style_transfer.json, OUT/results.md and OUT/cadence.png.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import torch
from matplotlib.figure import Figure

from gaitdrake.errors import ConfigError
from gaitdrake.vae import config
from gaitdrake.vae.run import Dist, collate, load_data, load_model, make_physics, windows
from gaitdrake.vae.train import train


def foot_strikes(contact_force: np.ndarray, dt: float, weight_n: float,
                 min_swing_s: float = 0.1, bridge_s: float = 0.03) -> list[float]:
    """contact_force [T, 8, 3] (N, FEET x FOOT_SPHERES order) -> sorted strike times (s).

    A foot is in contact while its total normal force exceeds 2 % BW, with unloaded gaps shorter
    than bridge_s bridged (stiff point contact makes a foot chatter at touchdown). A strike is
    the start of a contact that follows at least min_swing_s without contact and reaches 10 % BW.
    """
    fz = contact_force[:, :, 2]
    swing, bridge = int(round(min_swing_s / dt)), max(1, int(round(bridge_s / dt)))
    strikes = []
    for side in (slice(0, 4), slice(4, 8)):
        f = fz[:, side].sum(axis=1) / weight_n
        on = np.flatnonzero(f > 0.02)
        if on.size == 0:
            continue
        # contact intervals: runs of loaded steps joined across gaps shorter than `bridge`
        breaks = np.flatnonzero(np.diff(on) > bridge)
        starts = np.r_[on[0], on[breaks + 1]]
        ends = np.r_[on[breaks], on[-1]]
        for a, (s0, e0) in enumerate(zip(starts, ends)):
            gap = s0 - (ends[a - 1] + 1) if a else s0  # steps without contact before
            if a == 0 and s0 == 0:
                continue  # in contact from the start: not a strike
            if gap >= swing and f[s0:e0 + 1].max() > 0.10:
                strikes.append(s0 * dt)
    return sorted(strikes)


def cadence_of(strikes: list[float]) -> float:
    """steps/min from strike times (both feet), NaN with fewer than two."""
    if len(strikes) < 2 or strikes[-1] <= strikes[0]:
        return float("nan")
    return 60.0 * (len(strikes) - 1) / (strikes[-1] - strikes[0])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", type=Path, default=Path(__file__).parent / "configs" / "style_transfer.toml")
    p.add_argument("--out", type=Path, default=Path("runs/style_transfer"))
    args = p.parse_args(argv)
    cfg, study = read_study(args.config)
    run_dir = args.out / "run"
    if not (run_dir / "metrics.json").exists():
        train(cfg, run_dir, resume=(run_dir / "checkpoint.pt").exists())
    results = simulate_cadences(run_dir, **study)
    results.update(scores(results))
    (args.out / "style_transfer.json").write_text(json.dumps(results, indent=2))
    plot(args.out / "cadence.png", results)
    lines = results_lines(results)
    (args.out / "results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


def read_study(path: Path) -> tuple[object, dict]:
    """(RunConfig, dict(requested, frames, max_windows)) of a study config (bases merged)."""
    doc = config.read(path)
    study = doc.tables.get("study", {})
    cfg = doc.config(ignore=("study",))
    if "cadence" not in cfg.model.condition:
        raise ConfigError(f"{path}: [model] condition = {list(cfg.model.condition)}: expected "
                          "\"cadence\" among the names")
    return cfg, {"requested": [float(c) for c in study.get("cadences", [90, 100, 110, 120, 130])],
                 "frames": int(study.get("frames", 200)), "max_windows": int(study.get("windows", 8))}


@torch.no_grad()
def simulate_cadences(run_dir: Path, requested: list, frames: int, max_windows: int) -> dict:
    """The trained run's first test windows (z = μ) simulated under their own cadence and
    under each requested one; the cadence of each simulated gait (NaN: fewer than 2 strikes)."""
    model, cfg, _ = load_model(run_dir)
    _, _, test = load_data(cfg)
    ds = windows(test, frames, cfg, max_windows, cfg.seed)
    batch = collate([ds[i] for i in range(len(ds))])
    weight = model.skeleton.weight_n
    results = {"requested": requested, "frames": frames, "windows": len(ds),
               "data_cadence": [float(c) for c in batch["cadence"]], "simulated": {}}
    with make_physics(cfg, Dist()) as physics:
        mu, _ = model.encode(batch["x"], batch["xdot"], batch["mask"], model.condition(batch))

        def cadences(b):
            rolls = physics.simulate(*_controls(model, mu, frames, physics, b))
            return [cadence_of(foot_strikes(r.contact_force, r.dt, weight)) for r in rolls]

        results["reconstruction_cadence"] = cadences(batch)
        for c in requested:
            results["simulated"][str(c)] = cadences(dict(batch, cadence=torch.full_like(batch["cadence"], c)))
    return results


def _simulated(results: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(requested [C], simulated cadences [C, N], measurable [C, N])."""
    req = np.asarray(results["requested"], dtype=float)
    sim = np.array([results["simulated"][str(c)] for c in results["requested"]])
    return req, sim, np.isfinite(sim)


def scores(results: dict) -> dict:
    """Mean absolute error (steps/min), the pooled slope of simulated on requested cadence and
    the slope per window (the pooled slope mixes windows whose gaits run at other cadences)."""
    req, sim, ok = _simulated(results)
    mae = float(np.nanmean(np.abs(sim - req[:, None]))) if ok.any() else float("nan")
    slope = float(np.polyfit(np.repeat(req, ok.sum(1)), sim[ok], 1)[0]) if ok.sum() > 2 else float("nan")
    per_window = [float(np.polyfit(req[ok[:, w]], sim[ok[:, w], w], 1)[0])
                  if ok[:, w].sum() >= 3 else float("nan") for w in range(sim.shape[1])]
    return {"mean_abs_error_steps_per_min": mae, "slope": slope,
            "measurable_fraction": float(ok.mean()), "slope_per_window": per_window}


def plot(path: Path, results: dict) -> None:
    """Simulated against requested cadence, every window and the mean."""
    req, sim, ok = _simulated(results)
    fig = Figure(figsize=(5, 4))
    ax = fig.subplots()
    for i, c in enumerate(req):
        ax.plot(np.full(ok[i].sum(), c), sim[i][ok[i]], "o", alpha=0.5, color="C0")
    means = [np.nanmean(s) if np.isfinite(s).any() else np.nan for s in sim]
    ax.plot(req, means, "s-", color="C1", label="mean simulated")
    ax.plot(req, req, "k--", lw=1, label="requested")
    ax.set(xlabel="requested cadence (steps/min)", ylabel="simulated cadence (steps/min)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def results_lines(results: dict) -> list[str]:
    """results.md: the table per requested cadence, the scores, the plain reconstructions."""
    req, sim, ok = _simulated(results)
    n = results["windows"]
    lines = ["# Style transfer: cadence as the condition", "",
             f"{n} test windows of {results['frames']} frames (held-out subjects), z = μ of each "
             "window, cadence condition replaced by the requested value; cadence measured from "
             "simulated foot strikes.", "",
             "| requested (steps/min) | simulated mean ± sd | measurable windows |", "|---|---|---|"]
    for i, c in enumerate(req):
        s = sim[i][ok[i]]
        lines.append(f"| {c:.0f} | {s.mean():.1f} ± {s.std():.1f} | {ok[i].sum()}/{n} |" if s.size
                     else f"| {c:.0f} | no steps | 0/{n} |")
    own = np.array(results["reconstruction_cadence"])
    own_err = np.abs(own - np.array(results["data_cadence"]))
    own_line = (f"Under each window's own cadence (a plain reconstruction) the simulated cadence is "
                f"{np.nanmean(own):.1f} ± {np.nanstd(own):.1f} steps/min, off the data's by "
                f"{np.nanmean(own_err):.1f} on average ({np.isfinite(own).sum()}/{own.size} windows measurable)."
                if np.isfinite(own).any() else
                "Under each window's own cadence (a plain reconstruction) no window took two steps.")
    per_window = results["slope_per_window"]
    return lines + [
        "", f"Mean absolute error {results['mean_abs_error_steps_per_min']:.1f} steps/min; slope of "
        f"simulated on requested {results['slope']:.2f} (1 = perfect control); data cadence of "
        f"these windows {np.nanmean(results['data_cadence']):.1f} steps/min.", "",
        "Slope per window (≥ 3 measurable cadences): "
        + ", ".join("–" if math.isnan(v) else f"{v:.2f}" for v in per_window)
        + (f"; median {np.nanmedian(per_window):.2f}." if np.isfinite(per_window).any() else "."),
        "", own_line]


def _controls(model, mu, frames, physics, batch):
    """(x0 [N, 42], u [N, frames − 1, 15]) of the decoded rollouts under the batch's condition."""
    dec = model.decode(mu, frames, physics, c=model.condition(batch))
    return dec.state[:, 0].numpy(), dec.u.numpy()


if __name__ == "__main__":
    sys.exit(main())

"""`make demo`, the main job: train the physics VAE on the built-in synthetic corpus with the
curriculum for a few minutes, evaluate it on held-out subjects and write OUT/:

    config.toml, checkpoint.pt, metrics.jsonl, metrics.json (test_rmse_cm_mean/sd over the
    eval_length windows, per marker, budget; test_2s and test_whole: the same test subjects over
    2 s windows and whole trials, each {rmse_cm_mean, rmse_cm_sd, windows, diverged, ...} as
    gaitdrake.vae.evaluate.evaluate_lengths defines them), loss.png, markers.png, reconstructions/*.npz (Rollouts with `measured`),
    reconstructions.rrd (Rerun), audit/ (physics-consistency report), reconstruction.png
    (stick figure), samples/ (prior samples simulated, .npz + .c3d)

Run: python -m gaitdrake.cli.demo --out runs/demo [--config FILE.toml] [--resume]
The default config is the one shipped in the package (gaitdrake/resources/configs/demo.toml); a
variant can start from it with `base = "demo.toml"` and state only what differs.
`simulate_hold` (the standing skeleton under joint PD) is kept here for the skeleton tests.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from gaitdrake import resources
from gaitdrake.errors import GaitdrakeError
from gaitdrake.io.records import Rollout
from gaitdrake.vae import config
from gaitdrake.vae.evaluate import add_length_metrics, synthesize_samples
from gaitdrake.vae.run import Dist, load_data, make_physics
from gaitdrake.vae.train import train
from gaitdrake.viz.stickfigure import stick_figure_png

DEFAULT_CONFIG = resources.path("configs/demo.toml")
# Files a training run writes; a fresh demo removes them so that `make demo` can be re-run.
RUN_FILES = ("checkpoint.pt", "metrics.jsonl", "metrics.json", "config.toml", "loss.png",
             "markers.png", "reconstructions.rrd", "reconstruction.png")


def simulate_hold(skeleton, seconds: float, kp: float) -> dict:
    """Simulate from the standing pose with explicit joint PD toward it (kp in N m/rad; the model's
    implicit joint damping supplies the D term). kp = 0 is a passive collapse.

    Returns t [T] (s), x [T, 42], u [T-1, 15] (N m), fz [T-1] total vertical contact force (N).
    """
    plant, diagram, L = skeleton.plant, skeleton.diagram, skeleton.layout
    ctx = diagram.CreateDefaultContext()
    pctx = plant.GetMyContextFromRoot(ctx)
    x0 = skeleton.standing_x()
    plant.SetPositionsAndVelocities(pctx, x0)
    q_ref = x0[L.joint_q]
    port = diagram.get_input_port(0)
    n = int(round(seconds / skeleton.dt))
    xs, us, fz = [x0], [], []
    for _ in tqdm(range(n), desc=f"hold kp={kp:g}", unit="step", leave=False):
        x = xs[-1]
        u = np.clip(kp * (q_ref - x[L.joint_q]), -skeleton.torque_limit, skeleton.torque_limit)
        port.FixValue(ctx, u)
        ctx.SetDiscreteState(diagram.EvalUniquePeriodicDiscreteUpdate(ctx).get_vector().value())
        contacts = plant.get_contact_results_output_port().Eval(pctx)
        fz.append(sum(-contacts.point_pair_contact_info(i).contact_force()[2]
                      for i in range(contacts.num_point_pair_contacts())))
        xs.append(plant.GetPositionsAndVelocities(pctx).copy())
        us.append(u)
    return {"t": np.arange(n + 1) * skeleton.dt, "x": np.array(xs), "u": np.array(us),
            "fz": np.array(fz)}


def run(cfg, out: Path, *, resume: bool = False, samples: int = 2) -> dict:
    """Train + evaluate (gaitdrake.vae.train.train), the test RMSE over 2 s windows and whole
    trials (added to metrics.json), then a stick figure of a test reconstruction and `samples`
    prior samples. Returns the final metrics."""
    out.mkdir(parents=True, exist_ok=True)
    if not resume:
        for name in RUN_FILES:
            (out / name).unlink(missing_ok=True)
    data = load_data(cfg)  # read and prepared once: training and the longer evaluations share it
    physics = make_physics(cfg, Dist())  # one physics (and worker pool) for every stage
    try:
        metrics = train(cfg, out, resume=resume, data=data, physics=physics)
        metrics |= add_length_metrics(out, seconds=(2.0,), whole=True, data=data, physics=physics)
        recon = out / "reconstructions" / "test_00.npz"
        if recon.exists() and cfg.model.kind == "physics":
            stick_figure_png(out / "reconstruction.png", Rollout.load(recon))
        if samples and cfg.model.kind == "physics":
            _samples(cfg, out, samples, physics)
    finally:
        if physics is not None:
            physics.close()
    return metrics


def _samples(cfg, out: Path, n: int, physics) -> None:
    """`n` prior samples (conditioned on the mean of cfg.model.condition) into OUT/samples/;
    a diverged one is a warning: the trained run and its evaluation stand."""
    cond = dict(zip(cfg.model.condition, cfg.model.condition_mean)) if cfg.model.condition else None
    rep = synthesize_samples(out, n, out / "samples", condition=cond, physics=physics)
    for s in rep["samples"]:
        if s["diverged"]:
            print(f"warning: {s['name']} diverged ({s['reason']}); {s['frames']} frames written")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/demo"))
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    parser.add_argument("--resume", action="store_true", help="continue an interrupted demo")
    args = parser.parse_args(argv)
    try:
        return _demo(args)
    except KeyboardInterrupt:
        print("gaitdrake demo: interrupted", file=sys.stderr)
        return 130
    except (GaitdrakeError, FileNotFoundError, IsADirectoryError, PermissionError, ValueError) as e:
        print(f"gaitdrake demo: error: {e}", file=sys.stderr)  # one line, as the CLI's
        return 2


def _demo(args) -> int:
    cfg = config.load(args.config)
    st = " -> ".join(f"{s.length} frames x {s.epochs} epochs" for s in cfg.train.stages)
    print(f"gaitdrake demo: {cfg.model.kind} VAE ({cfg.model.controller} controller) on the "
          f"built-in corpus; curriculum {st}; budget {cfg.train.budget_seconds:.0f} s; out {args.out}")
    m = run(cfg, args.out, resume=args.resume)
    print(json.dumps({k: m[k] for k in ("test_rmse_cm_mean", "test_rmse_cm_sd", "test_windows",
                                        "best_val_rmse_cm", "budget")}, indent=2))
    print(f"held-out test RMSE {m['test_rmse_cm_mean']:.2f} ± {m['test_rmse_cm_sd']:.2f} cm "
          f"after {m['budget']['iterations']} iterations / {m['budget']['seconds']:.0f} s; "
          f"wrote {args.out}/")
    for key, what in (("test_2s", "2 s windows"), ("test_whole", "whole trials")):
        b = m[key]
        rmse = "none simulated" if b["rmse_cm_mean"] is None else \
            f"{b['rmse_cm_mean']:.2f} ± {b['rmse_cm_sd']:.2f} cm"
        print(f"  over {what}: {rmse} ({b['windows']} windows, {b['diverged']} diverged)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Tracking benchmark: marker RMSE and wall time of each tracking configuration.

1. short: 20 steps of our own simulator (PD-driven motion from standing, tests/test_track.py's
   truth) tracked from a perturbed start; an exact fit exists, so the RMSE measures the optimizer.
2. cycle: one full gait cycle of a synthetic walk (gaitdrake.data.synth; 1.75 m, 75 kg, 1.2 m/s at
   the natural cadence), tracked from its IK; acceptance target ≤ 1.0 cm marker RMSE.
   --trials K adds other synthetic bodies and speeds, --corpus-trials K the first trials of
   the first K subjects of the built-in corpus (with their style offsets and asymmetry).

Run: .venv/bin/python benchmarks/track.py [--json OUT] [--skip-cycle] [--methods a,b]
Methods: gauss-newton (Gauss-Newton shooting windows, then the whole-trial iLQR refinement of
TrackConfig.refine_iterations); suffix "-windows" (gauss-newton-windows) drops the refinement;
suffix "-rawloss" optimises the raw markers and fits the scaling afterwards
(TrackConfig.scaling_in_loss = False); suffix "-staged" does that with 80 refinement
iterations, then polishes with 30 more with the scaling in the loss (polish_iterations);
suffix "-ownbody" applies the first start of the own-body preset of `gaitdrake track`
(gaitdrake.track.presets); method "own-body-best" runs all its starts and keeps the best fit.
The cycle runs gauss-newton-windows and gauss-newton by default: the refinement's effect, side
by side.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from gaitdrake.body.skeleton import MARKERS, Subject  # noqa: E402
from gaitdrake.data import synth  # noqa: E402
from gaitdrake.physics.bridge import Physics  # noqa: E402
from gaitdrake.track import shooting as TR  # noqa: E402
from gaitdrake.track.presets import preset_starts, track_best  # noqa: E402
from test_track import pd_motion, perturbed_guess  # noqa: E402


def method_config(name: str, base):
    if name.endswith("-ownbody"):  # the first start of the "own-body" preset
        own, default = preset("own-body"), preset("generic")
        changes = {f.name: getattr(own, f.name) for f in dataclasses.fields(own)
                   if getattr(own, f.name) != getattr(default, f.name)}
        return method_config(name[:-len("-ownbody")], dataclasses.replace(base, **changes))
    if name.endswith("-staged"):  # raw-loss windows and 80 refinement its, then 30 with the scaling
        return method_config(name[:-len("-staged")], dataclasses.replace(
            base, scaling_in_loss=False, refine_iterations=80, polish_iterations=30))
    if name.endswith("-rawloss"):  # optimise the raw markers; the scaling is fitted afterwards
        return method_config(name[:-len("-rawloss")], dataclasses.replace(base, scaling_in_loss=False))
    if name.endswith("-windows"):  # the windows alone, without the whole-trial refinement
        return method_config(name[:-len("-windows")], dataclasses.replace(base, refine_iterations=0))
    if name != "gauss-newton":
        raise SystemExit(f"method {name!r}: expected gauss-newton with suffixes (see the docstring)")
    return base


def preset(name: str):
    """The first start of a preset (gaitdrake.track.presets)."""
    return preset_starts(name)[0]


def parse_settings(items) -> dict:
    """["w_torque=0.01", ...] -> {"w_torque": 0.01}, typed as the TrackConfig field's default."""
    defaults = dataclasses.asdict(TR.TrackConfig())
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in defaults:
            raise SystemExit(f"--set {item!r}: expected FIELD=VALUE with FIELD a TrackConfig field")
        kind = type(defaults[key])
        out[key] = (value.lower() in ("1", "true", "yes")) if kind is bool else kind(value)
    return out


def short_problem(physics, methods, iterations: int) -> dict:
    truth = pd_motion(physics, 20)
    guess = perturbed_guess(truth, 0.01)
    mask = np.ones(truth.markers.shape[:2], bool)
    out = {}
    for m in methods:
        base = TR.TrackConfig(fit_scaling=False, kp=0.0, iterations=iterations, window=20,
                              overlap=0)
        t = time.perf_counter()
        res = TR.track_markers(truth.markers, mask, MARKERS, physics=physics,
                               config=method_config(m, base), x_ik=guess)
        out[m] = {"marker_rmse_mm": 1e3 * res.marker_rmse_m,
                  "initial_rmse_mm": 1e3 * res.initial_rmse_m,
                  "seconds": time.perf_counter() - t, "converged": res.converged,
                  "evaluations": sum(len(h) for h in res.history)}
        print(f"short 20 steps  {m:18s} RMSE {out[m]['marker_rmse_mm']:.3f} mm "
              f"(start {out[m]['initial_rmse_mm']:.1f} mm)  {out[m]['seconds']:.1f} s", flush=True)
    return out


# Synthetic trials of the cycle problem: (name, height m, mass kg, speed m/s, seed). The first is
# the benchmark's reference; --trials K adds the next ones (other bodies and speeds).
TRIALS = (("bench", 1.75, 75.0, 1.2, 0), ("small", 1.60, 58.0, 1.0, 1), ("tall", 1.88, 88.0, 1.45, 2))


def corpus_specs(k: int) -> list:
    """The first trial of each of the first k subjects of the built-in corpus (gaitdrake.data.synth
    corpus_plan: per-subject style offsets, asymmetry and trunk lean, which TRIALS lack)."""
    plan = synth.corpus_plan(8, 2, 0)  # the built-in corpus (gaitdrake.data.synth.default_corpus)
    return [("corpus", it) for it in plan[::2][:k]]


def cycle_problem(physics, methods, config_changes: dict, save_dir=None, spec=TRIALS[0]) -> dict:
    if spec[0] == "corpus":  # a corpus_plan item, generated as the corpus does (3 s, 100 Hz)
        it = spec[1]
        subject, speed = it["subject"], it["speed_m_s"]
        trial = synth.generate_item(it, 3.0, 100.0, False)[0].trial
        name, height, mass, cadence = subject.name, subject.height_m, subject.mass_kg, None
    else:
        name, height, mass, speed, seed = spec
        subject = synth.SynthSubject(name, height, mass)
        cadence = synth.natural_cadence(speed, height)
        trial = synth.generate_trial(subject, speed, cadence, seconds=2.5, seed=seed)
    out = {"trial": trial.source, "height_m": height, "mass_kg": mass, "speed_m_s": speed,
           "cadence_steps_per_min": cadence}
    for m in methods:
        t = time.perf_counter()
        if m == "own-body-best":  # every start of the own-body preset, the best fit kept
            configs = [dataclasses.replace(c, **config_changes) for c in preset_starts("own-body")]
            res = track_best(trial, configs, physics=physics(subject), cycles=1)
            config = configs[res.rollout.meta["start"]]
        else:
            config = dataclasses.replace(method_config(m, TR.TrackConfig()), **config_changes)
            res = TR.track_trial(trial, physics=physics(subject), config=config, cycles=1)
        sec = time.perf_counter() - t
        ro = res.rollout
        if save_dir is not None:
            save_dir.mkdir(parents=True, exist_ok=True)
            ro.save(save_dir / f"cycle_{name}_{m}.npz")
        d = np.linalg.norm(ro.markers - np.nan_to_num(ro.measured), axis=2)
        ok = np.isfinite(ro.measured).all(axis=2)
        per_frame = np.sqrt(np.array([np.mean(d[k][ok[k]] ** 2) for k in range(len(d))]))
        out[m] = {"marker_rmse_cm": 100 * res.marker_rmse_m,
                  "initial_rmse_cm": 100 * res.initial_rmse_m,
                  "max_frame_rmse_cm": float(100 * per_frame.max()),
                  "steps": int(ro.u.shape[0]), "seconds_per_cycle": sec,
                  "converged": res.converged, "config": dataclasses.asdict(config),
                  "frame_rmse_cm_every_10": np.round(100 * per_frame[::10], 2).tolist(),
                  "window_final_cost": [round(h[-1], 4) for h in res.history],
                  "refine_cost": [round(c, 4) for c in res.refine_history],
                  "polish_cost": [round(c, 4) for c in res.polish_history],
                  "meets_1cm": bool(res.marker_rmse_m <= 0.01),
                  "starts_rmse_cm": res.rollout.meta.get("starts_rmse_cm")}
        print(f"gait cycle ({ro.u.shape[0]} steps) {m:18s} RMSE {100 * res.marker_rmse_m:.2f} cm "
              f"(warm start {100 * res.initial_rmse_m:.2f} cm, worst frame "
              f"{100 * per_frame.max():.2f} cm)  {sec:.0f} s/cycle", flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, help="write the results here")
    ap.add_argument("--methods", default="gauss-newton")
    ap.add_argument("--short-methods", default=None, help="methods of the short problem")
    ap.add_argument("--cycle-methods", default="gauss-newton-windows,gauss-newton", help="methods of the gait cycle")
    ap.add_argument("--skip-short", action="store_true")
    ap.add_argument("--skip-cycle", action="store_true")
    ap.add_argument("--skip-reference", action="store_true",
                    help="of the cycles, skip the reference trial (e.g. with --corpus-trials)")
    ap.add_argument("--short-iterations", type=int, default=15)
    ap.add_argument("--window", type=int, default=None)
    ap.add_argument("--overlap", type=int, default=None)
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--workers", type=int, default=0,
                    help="physics worker processes (0: in-process, one core; 2: both cores)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a TrackConfig field of every method (e.g. w_torque=0.01)")
    ap.add_argument("--save", type=Path, default=None, help="write the tracked cycles here (.npz)")
    ap.add_argument("--trials", type=int, default=1, choices=range(1, len(TRIALS) + 1),
                    help="synthetic trials of the cycle problem (1 = the reference only)")
    ap.add_argument("--corpus-trials", type=int, default=0, metavar="K",
                    help="also track the first trial of the first K built-in corpus subjects")
    args = ap.parse_args(argv)
    physics = Physics(workers=args.workers)
    result = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                          "load_avg_start": os.getloadavg(), "workers": args.workers}}
    short_methods = (args.short_methods or args.methods).split(",")
    if not args.skip_short:
        result["short"] = short_problem(physics, short_methods, args.short_iterations)
    if not args.skip_cycle:
        changes = {k: v for k, v in (("window", args.window), ("overlap", args.overlap),
                                     ("iterations", args.iterations)) if v is not None}
        changes.update(parse_settings(args.set))
        methods = args.cycle_methods.split(",")
        bodies = {}

        def physics_for(subject):  # one Physics per body; the reference reuses the short one's
            key = (subject.height_m, subject.mass_kg)
            if key == (physics.subject.height_m, physics.subject.mass_kg):
                return physics
            if key not in bodies:
                bodies[key] = Physics(Subject(*key), workers=args.workers)
            return bodies[key]

        if not args.skip_reference:
            result["cycle"] = cycle_problem(physics_for, methods, changes, args.save, TRIALS[0])
        more = list(TRIALS[1:args.trials]) + corpus_specs(args.corpus_trials)
        if more:
            result["more_cycles"] = [cycle_problem(physics_for, methods, changes, args.save, t)
                                     for t in more]
        for p in bodies.values():
            p.close()
    result["machine"]["load_avg_end"] = os.getloadavg()
    physics.close()
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

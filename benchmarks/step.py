"""Cost of the physics step and of its exact Jacobian, side by side in one run.

Run: python benchmarks/step.py [--quick] --json OUT.json

All per-step figures are per batch element (ms), medians over repetitions, measured on the same
states (standing, in contact, random velocities and nonzero torques). Wall-clock times on a
shared machine vary with the load of other processes; the JSON records the load average and
the process CPU time of the single-threaded methods as well.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def timed(fn, reps: int) -> tuple[float, float]:
    """Median wall and CPU time (s) of fn() over reps calls."""
    wall, cpu = [], []
    for _ in range(reps):
        w, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - c)
    return statistics.median(wall), statistics.median(cpu)


def states(skeleton, B: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    L = skeleton.layout
    x = np.tile(skeleton.standing_x(), (B, 1))
    x[:, L.nq:] += rng.normal(0.0, 0.3, (B, L.nv))
    x[:, L.base_rpy_q[2]] += rng.normal(0.0, 0.5, B)
    return x, rng.normal(0.0, 20.0, (B, L.nu))


def naive_jacobian(engine, x, u):
    """The DESIGN.md baseline: one Python-level AutoDiffXd step per element, all 57 seeded."""
    from pydrake.autodiffutils import ExtractGradient, InitializeAutoDiff

    port = engine.diagram_ad.get_input_port(0)
    ctx = engine.context_ad
    out = []
    for b in range(x.shape[0]):
        z = InitializeAutoDiff(np.concatenate([x[b], u[b]]))[:, 0]
        ctx.SetDiscreteState(z[:x.shape[1]])
        port.FixValue(ctx, z[x.shape[1]:])
        r = engine.diagram_ad.EvalUniquePeriodicDiscreteUpdate(ctx).get_vector().CopyToVector()
        out.append(ExtractGradient(r))
    return out


def fd_jacobian(engine, x, u, h=1e-7, central=False):
    """[42, 57] finite-difference Jacobian of one element with the double step."""
    z = np.concatenate([x, u])
    nx = x.size
    f0 = None if central else engine.step(x[None], u[None])[0]
    J = np.empty((nx, z.size))
    for i in range(z.size):
        zp = z.copy()
        zp[i] += h
        fp = engine.step(zp[None, :nx], zp[None, nx:])[0]
        if central:
            zm = z.copy()
            zm[i] -= h
            J[:, i] = (fp - engine.step(zm[None, :nx], zm[None, nx:])[0]) / (2 * h)
        else:
            J[:, i] = (fp - f0) / h
    return J


def rollout_backward(physics, B: int, T: int, seed: int = 1) -> float:
    """Seconds for a differentiable B x T rollout (held by joint PD plus noise) and backward."""
    import torch

    sk = physics.skeleton
    L = sk.layout
    x0 = torch.tensor(np.tile(sk.standing_x(), (B, 1)), requires_grad=True)
    noise = torch.tensor(np.random.default_rng(seed).normal(0.0, 10.0, (T, B, L.nu)),
                         requires_grad=True)
    q_ref = x0.detach()[:, L.joint_q]
    start = time.perf_counter()
    x, loss = x0, 0.0
    for t in range(T):
        u = 3000.0 * (q_ref - x[:, L.joint_q]) + noise[t]
        x = physics.step(x, u, t=t)
        loss = loss + x[:, L.base_xyz_q[2]].sum()
    loss.backward()
    assert torch.isfinite(noise.grad).all() and torch.isfinite(x0.grad).all()
    return time.perf_counter() - start


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repetitions, T = 20")
    parser.add_argument("--json", type=Path, required=True)
    args = parser.parse_args(argv)

    from gaitdrake.physics import Physics

    reps = 3 if args.quick else 7
    B = 16
    T = 20 if args.quick else 200
    res: dict = {"B": B, "cores": os.cpu_count(), "load_average_start": os.getloadavg()[0]}
    with Physics(workers=0) as ph:
        eng = ph._local
        x, u = states(ph.skeleton, B)

        w, c = timed(lambda: eng.step(x, u), reps)
        res["double_step_ms"], res["double_step_cpu_ms"] = 1e3 * w / B, 1e3 * c / B
        w, c = timed(lambda: naive_jacobian(eng, x, u), reps)
        res["naive_autodiff_step_ms"], res["naive_autodiff_step_cpu_ms"] = 1e3 * w / B, 1e3 * c / B
        nfd = 4
        w, c = timed(lambda: [fd_jacobian(eng, x[b], u[b]) for b in range(nfd)], reps)
        res["fd_jacobian_ms"] = 1e3 * w / nfd

        variants = {}
        for seeding in ("full", "reduced"):
            for threads in (1, 2):
                eng.seeding, eng.threads = seeding, threads
                eng._setup_seeding()
                w, c = timed(lambda: eng.jacobians(x, u), reps)
                variants[f"batch_{seeding}_{threads}thread"] = {"wall_ms": 1e3 * w / B,
                                                                "cpu_ms": 1e3 * c / B}
        eng.seeding, eng.threads = "reduced", 1
        eng._setup_seeding()

        # Accuracy of the shipped method (reduced seeding) vs central differences.
        _, A, Bu = ph.step_jacobians(x[:4], u[:4])
        errs = []
        for b in range(4):
            J = np.concatenate([A[b], Bu[b]], axis=1)
            J_fd = fd_jacobian(eng, x[b], u[b], h=1e-6, central=True)
            errs.append(float(np.linalg.norm(J - J_fd) / np.linalg.norm(J_fd)))
        res["jacobian_fd_rel_error"] = max(errs)
        naive_J = naive_jacobian(eng, x[:4], u[:4])
        res["naive_vs_shipped_rel_diff"] = max(
            float(np.linalg.norm(np.concatenate([A[b], Bu[b]], 1) - naive_J[b]) / np.linalg.norm(naive_J[b]))
            for b in range(4))
        res["rollout_backward_s_1worker"] = rollout_backward(ph, B, T)

    with Physics(workers=2) as ph2:
        w, c = timed(lambda: ph2.step_jacobians(x, u), reps)
        variants["pool_reduced_2workers"] = {"wall_ms": 1e3 * w / B, "cpu_ms_parent": 1e3 * c / B}
        res["rollout_backward_s_2workers"] = rollout_backward(ph2, B, T)
    res["T"] = T
    if args.quick:
        res["note"] = f"--quick: T = {T} instead of 200, {reps} repetitions"
    res["parallel_efficiency"] = res["rollout_backward_s_1worker"] / (2 * res["rollout_backward_s_2workers"])
    res["jacobian_variants"] = variants
    best = min(variants, key=lambda k: variants[k]["wall_ms"])
    res["jacobian_step_ms"] = variants[best]["wall_ms"]
    res["jacobian_method"] = best
    res["jacobian_step_ms_1core"] = variants["batch_reduced_1thread"]["wall_ms"]
    res["jacobian_over_naive"] = res["jacobian_step_ms"] / res["naive_autodiff_step_ms"]
    res["nimble_jacobian_ms"] = None
    res["nimble_fd_rel_error"] = None
    res["nimble_reason"] = ("nimblephysics is not installed in this environment (it needs numpy < 2 "
                            "and its own environment); DESIGN.md records 1.7 ms with a 41-100 % "
                            "wrong state Jacobian")
    res["load_average_end"] = os.getloadavg()[0]
    text = json.dumps(res, indent=2)
    print(text)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

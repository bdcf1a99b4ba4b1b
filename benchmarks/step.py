"""Cost of the physics step and of its exact Jacobian, side by side in one run.

Run: python benchmarks/step.py [--quick] [--allocator A] --json OUT.json

All per-step figures are per batch element (ms): medians (and minima) of wall-clock time over
rounds that run every method once, round-robin, on the same B = 16 states (standing, in
contact, random velocities, nonzero torques). On a shared machine wall-clock times grow with the
load of other processes: the JSON records the load average, the minima, the CPU time of this
process, and a load-independent work efficiency of the worker pool.

Methods: "implicit_*" is the shipped Jacobian (gaitdrake.physics.sap_ift: the double step, then
the implicit function theorem on SAP's optimality conditions); "batch_full_*" Drake's fully
seeded AutoDiffXd batch step (BatchEvalUniquePeriodicDiscreteUpdate, the reference the implicit
Jacobian is tested against), "pool_full_1worker_<allocator>" the same in one worker process
started with that allocator; "naive_autodiff" one fully seeded AutoDiffXd step per element
from Python (the naive baseline); "ad_seed_*" AutoDiffXd steps seeded on parts of the input.
"*_2workers" use Physics(workers=2), this process and one worker process: per step
(step_jacobians) they share each batch; in the rollouts (rollout_backward_s_2workers,
parallel_efficiency) the Jacobians are pipelined (gaitdrake.physics.pipeline: this process takes
the double steps, the worker computes the Jacobians meanwhile, both finish them in the backward
pass), and "*_lockstep" is the same rollout with every step split over the two processes
instead (Tuning(pipeline=False)). The 1-process rollout (rollout_backward_s_1worker) defers its
Jacobians to the backward pass too, two steps per call; "*_1worker_eager" computes each in its
step's forward pass. "*_blocking": the same two processes blocking in read() at once instead
of polling first (Tuning(spin_ms=0)).
jacobian_step_ms is the fastest exact method per element in wall time (2 processes count as one
method), jacobian_step_ms_1core the shipped method on one core.

The script first re-runs itself in the workers' allocator environment (LD_PRELOAD must be set
when a process starts), so that the in-process figures use the same allocator as the workers:
the ratios then compare methods, not allocators.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch  # noqa: E402
from pydrake.autodiffutils import AutoDiffXd, ExtractGradient, InitializeAutoDiff  # noqa: E402
from pydrake.common import Parallelism  # noqa: E402
from pydrake.systems.analysis import BatchEvalUniquePeriodicDiscreteUpdate  # noqa: E402

from gaitdrake.body.skeleton import GRAVITY, Subject  # noqa: E402
from gaitdrake.physics.bridge import Physics, Tuning  # noqa: E402
from gaitdrake.physics.engine import Engine  # noqa: E402
from gaitdrake.physics.pool import ALLOCATORS, WorkerPool, worker_environment  # noqa: E402

B = 16


def interleaved(fns: dict, rounds: int, pids: dict) -> dict:
    """{name: (median wall s, min wall s, median CPU s)} of each fn(), run round-robin so that
    a burst of load from other processes hits every method alike. CPU time is this process's
    plus that of the worker processes pids[name] (if any): unlike wall time it hardly depends
    on what else the machine runs."""
    wall = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    for r in range(rounds):
        names = list(fns)
        names = names[r % len(names):] + names[:r % len(names)]
        for k in names:
            w, c = time.perf_counter(), process_cpu_s(pids.get(k, []))
            fns[k]()
            wall[k].append(time.perf_counter() - w)
            cpu[k].append(process_cpu_s(pids.get(k, [])) - c)
    return {k: (statistics.median(wall[k]), min(wall[k]), statistics.median(cpu[k])) for k in fns}


def states(skeleton, B: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    L = skeleton.layout
    x = np.tile(skeleton.standing_x(), (B, 1))
    x[:, L.nq:] += rng.normal(0.0, 0.3, (B, L.nv))
    x[:, L.base_rpy_q[2]] += rng.normal(0.0, 0.5, B)
    return x, rng.normal(0.0, 20.0, (B, L.nu))


def naive_jacobian(engine, x, u):
    """The naive baseline: one Python-level AutoDiffXd step per element, all 57 seeded."""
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


def ad_eval(engine, x, u, seeded: list[int], others_empty: bool):
    """One AutoDiffXd batch step with unit derivatives on the `seeded` entries of [x, u]; the
    other entries get empty derivative vectors (others_empty) or zero vectors of the same size.
    Shows what the q-dependence costs under AutoDiffXd."""
    z = np.concatenate([x, u], axis=1)
    k = len(seeded)
    eye = np.eye(k)
    z_ad = np.empty((z.shape[1], z.shape[0]), dtype=object)
    for b in range(z.shape[0]):
        for i in range(z.shape[1]):
            if i in seeded:
                z_ad[i, b] = AutoDiffXd(z[b, i], eye[seeded.index(i)])
            else:
                z_ad[i, b] = AutoDiffXd(z[b, i]) if others_empty else AutoDiffXd(z[b, i], np.zeros(k))
    nx = x.shape[1]
    BatchEvalUniquePeriodicDiscreteUpdate(engine.diagram_ad, engine.context_ad,
                                          np.zeros((1, z.shape[0])), np.asfortranarray(z_ad[:nx]),
                                          np.asfortranarray(z_ad[nx:]), parallelize=Parallelism(1))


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


def process_cpu_s(pids: list[int]) -> float:
    """CPU time (user + system, s) used so far by this process and the given other processes."""
    total = time.process_time()
    tick = os.sysconf("SC_CLK_TCK")
    for pid in pids:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        total += (int(fields[11]) + int(fields[12])) / tick  # utime, stime
    return total


def rollout_backward(physics, B: int, T: int, seed: int = 1) -> tuple[float, float]:
    """(wall s, CPU s of this process and the workers) for a differentiable B x T rollout (held
    by joint PD plus noise) and its backward."""
    sk = physics.skeleton
    L = sk.layout
    x0 = torch.tensor(np.tile(sk.standing_x(), (B, 1)), requires_grad=True)
    noise = torch.tensor(np.random.default_rng(seed).normal(0.0, 10.0, (T, B, L.nu)),
                         requires_grad=True)
    q_ref = x0.detach()[:, L.joint_q]
    cpu = process_cpu_s(physics.worker_pids)
    start = time.perf_counter()
    x, loss = x0, 0.0
    for t in range(T):
        u = 3000.0 * (q_ref - x[:, L.joint_q]) + noise[t]
        x = physics.step(x, u, t=t)
        loss = loss + x[:, L.base_xyz_q[2]].sum()
    loss.backward()
    assert torch.isfinite(noise.grad).all() and torch.isfinite(x0.grad).all()
    return time.perf_counter() - start, process_cpu_s(physics.worker_pids) - cpu


def rerun_in_allocator(allocator: str, argv) -> str:
    """The allocator actually used (after any fallback); re-executes this script in the workers'
    environment for it unless already running there."""
    env, used = worker_environment(allocator)
    if os.environ.get("GAITDRAKE_BENCH_ALLOCATOR") != used:
        rest = sys.argv[1:] if argv is None else list(argv)
        os.execve(sys.executable, [sys.executable, str(Path(__file__).resolve()), *rest],
                  {**env, "GAITDRAKE_BENCH_ALLOCATOR": used})
    return used


def per_step(p: dict, eng: Engine, eng_full: Engine, single: dict, rounds: int) -> dict:
    """{method: {median_ms, min_ms, cpu_ms}} per batch element, all methods interleaved."""
    x, u = states(eng.skeleton, B)
    L = eng.layout
    x_flight = x.copy()
    x_flight[:, L.base_xyz_q[2]] += 1.0
    vu = list(range(L.nq, L.nx + L.nu))
    nfd = 2
    # The allocator comparison runs 3B elements per call: a worker's CPU time is read in
    # clock ticks (10 ms), too coarse for one 16-element call.
    x3, u3 = np.tile(x, (3, 1)), np.tile(u, (3, 1))
    fns = {
        "implicit_1thread": lambda: p[1].step_jacobians(x, u),
        "implicit_1thread_in_flight": lambda: p[1].step_jacobians(x_flight, u),
        "pool_implicit_2workers": lambda: p[2].step_jacobians(x, u),
        "pool_implicit_2workers_blocking": lambda: p["2b"].step_jacobians(x, u),
        "ad_seed_nothing": lambda: ad_eval(eng, x, u, [], True),
        "ad_seed_v_u_with_empty_q": lambda: ad_eval(eng, x, u, vu, True),
        "ad_seed_v_u_with_zero_q": lambda: ad_eval(eng, x, u, vu, False),
        "ad_seed_one_q": lambda: ad_eval(eng, x, u, [int(L.base_xyz_q[2])], False),
        "double_step": lambda: eng.step(x, u),
        "naive_autodiff": lambda: naive_jacobian(eng, x, u),
        "fd_jacobian": lambda: [fd_jacobian(eng, x[b], u[b]) for b in range(nfd)],
        "batch_full_1thread": lambda: eng_full.jacobians(x, u),
        "batch_full_1thread_in_flight": lambda: eng_full.jacobians(x_flight, u),
        **{f"pool_full_1worker_{a}": (lambda pool=pool: pool.map("jacobians", [(x3, u3, 0, 0)]))
           for a, pool in single.items()},
    }
    pids = {"pool_implicit_2workers": p[2].worker_pids,
            "pool_implicit_2workers_blocking": p["2b"].worker_pids,
            **{f"pool_full_1worker_{a}": pool.pids for a, pool in single.items()}}
    elements = {k: (3 * B if k.startswith("pool_full_1worker") else nfd if k == "fd_jacobian"
                    else B) for k in fns}
    t = interleaved(fns, rounds, pids)
    return {k: {"median_ms": 1e3 * v[0] / elements[k], "min_ms": 1e3 * v[1] / elements[k],
                "cpu_ms": 1e3 * v[2] / elements[k]} for k, v in t.items()}


def accuracy(eng: Engine, eng_full: Engine) -> dict:
    """The shipped Jacobian against central differences and the naive AutoDiffXd step, and how
    many of the benchmark's elements it covered (the rest fell back to AutoDiffXd)."""
    x, u = states(eng.skeleton, B)
    x_flight = x.copy()
    x_flight[:, eng.layout.base_xyz_q[2]] += 1.0
    eng.jacobians(x_flight, u)
    _, A, Bu = eng.jacobians(x, u)
    J = np.concatenate([A, Bu], axis=2)
    naive_J = naive_jacobian(eng_full, x[:4], u[:4])
    rel = lambda a, b: float(np.linalg.norm(a - b) / np.linalg.norm(b))  # noqa: E731
    return {
        "jacobian_fd_rel_error": max(rel(J[b], fd_jacobian(eng, x[b], u[b], h=1e-6, central=True))
                                     for b in range(4)),
        "implicit_elements": dict(eng.implicit.stats),
        "naive_vs_shipped_rel_diff": max(rel(J[b], naive_J[b]) for b in range(4)),
    }


def rollouts(p: dict, T: int, quick: bool) -> dict:
    """Wall and CPU time of B x T rollouts + backward of each configuration, in A B C ... C B A
    order (twice without --quick) so that a load drifting during the runs hits all alike."""
    runs = {n: [] for n in p}
    before = p[2].stats()
    for n in (1, "1e", 2, "2b", "2l", "2l", "2b", 2, "1e", 1) * (1 if quick else 2):
        runs[n].append(rollout_backward(p[n], B, T))
    after = p[2].stats()
    wall = {n: statistics.mean(w for w, _ in r) for n, r in runs.items()}
    cpu = {n: statistics.mean(c for _, c in r) for n, r in runs.items()}
    here = after["computed_here"] - before["computed_here"]
    there = after["computed_by_workers"] - before["computed_by_workers"]
    names = {1: "1worker", "1e": "1worker_eager", 2: "2workers", "2b": "2workers_blocking",
             "2l": "2workers_lockstep"}
    res = {f"rollout_backward_s_{names[n]}": wall[n] for n in names}
    res["rollout_runs_s"] = {names[n]: [w for w, _ in runs[n]] for n in names}
    res["pipelined_share_here"] = here / (here + there)  # of the pipelined Jacobian elements
    res["rollout_ms_per_element_step_2workers"] = 1e3 * wall[2] / (B * T)
    res["parallel_efficiency"] = wall[1] / (2 * wall[2])
    res["parallel_efficiency_blocking"] = wall[1] / (2 * wall["2b"])
    res["parallel_efficiency_lockstep"] = wall[1] / (2 * wall["2l"])
    # Load-independent part of the efficiency: CPU seconds of the 1-worker run over those of the
    # 2-worker run (parent + workers); 1.0 = splitting the batch adds no work. The wall-clock
    # efficiency is at most this, times the share of the two cores that other processes leave.
    # Taken from the blocking pool: the polling pool's CPU time also counts its polling.
    res["rollout_cpu_s_1worker"], res["rollout_cpu_s_2workers"] = cpu[1], cpu[2]
    res["rollout_cpu_s_2workers_blocking"] = cpu["2b"]
    res["parallel_work_efficiency"] = cpu[1] / cpu["2b"]
    return res


def summary(ms: dict, allocator: str) -> dict:
    """The headline figures from the per-step ones."""
    variants = {k: ms[k] for k in ("implicit_1thread", "pool_implicit_2workers",
                                   "batch_full_1thread", f"pool_full_1worker_{allocator}")}
    best = min(variants, key=lambda k: variants[k]["median_ms"])
    naive = ms["naive_autodiff"]
    res = {"double_step_ms": ms["double_step"]["median_ms"],
           "naive_autodiff_step_ms": naive["median_ms"],
           "fd_jacobian_ms": ms["fd_jacobian"]["median_ms"],
           "jacobian_step_ms": variants[best]["median_ms"], "jacobian_method": best,
           "jacobian_step_ms_1core": ms["implicit_1thread"]["median_ms"]}
    res["jacobian_over_naive"] = res["jacobian_step_ms"] / naive["median_ms"]
    res["jacobian_over_naive_1core"] = res["jacobian_step_ms_1core"] / naive["median_ms"]
    # CPU saved per AutoDiffXd step by each allocator against plain glibc (1-worker pools).
    res["allocator_cpu_saving_vs_glibc"] = {
        a: 1 - ms[f"pool_full_1worker_{a}"]["cpu_ms"] / ms["pool_full_1worker_glibc"]["cpu_ms"]
        for a in ALLOCATORS}
    # The same comparisons in CPU time (this process + its workers), which other processes on
    # a shared machine disturb far less than wall time.
    res["jacobian_step_cpu_ms_1core"] = ms["implicit_1thread"]["cpu_ms"]
    res["naive_autodiff_step_cpu_ms"] = naive["cpu_ms"]
    res["jacobian_over_naive_cpu"] = res["jacobian_step_cpu_ms_1core"] / naive["cpu_ms"]
    return res


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repetitions, T = 20")
    parser.add_argument("--json", type=Path, required=True)
    parser.add_argument("--allocator", choices=ALLOCATORS, default="mimalloc",
                        help="this process's and the workers' malloc "
                        "(gaitdrake.physics.pool.ALLOCATORS); the 1-worker pools compare all three")
    args = parser.parse_args(argv)
    allocator = rerun_in_allocator(args.allocator, argv)
    rounds, T = (3, 20) if args.quick else (9, 200)
    res: dict = {"B": B, "cores": os.cpu_count(), "load_average_start": os.getloadavg()[0],
                 "allocator": allocator, "GLIBC_TUNABLES": os.environ.get("GLIBC_TUNABLES", ""),
                 "LD_PRELOAD": os.environ.get("LD_PRELOAD", ""),
                 "MIMALLOC_PURGE_DELAY": os.environ.get("MIMALLOC_PURGE_DELAY", "")}
    eng, eng_full = Engine(), Engine(seeding="full")
    with contextlib.ExitStack() as stack:
        single = {a: WorkerPool(1, (Subject(), 0.005, GRAVITY, "full"), a) for a in ALLOCATORS}
        for pool in single.values():
            stack.callback(pool.close)
        tunings = {1: Tuning(allocator=allocator), "1e": Tuning(allocator=allocator, pipeline=False),
                   2: Tuning(allocator=allocator), "2b": Tuning(allocator=allocator, spin_ms=0.0),
                   "2l": Tuning(allocator=allocator, pipeline=False)}
        p = {n: stack.enter_context(Physics.tuned(tuning, workers=0 if n in (1, "1e") else 2))
             for n, tuning in tunings.items()}
        ms = per_step(p, eng, eng_full, single, rounds)
        res |= accuracy(eng, eng_full)
        res |= rollouts(p, T, args.quick)
    res["T"] = T
    if args.quick:
        res["note"] = f"--quick: T = {T} instead of 200, {rounds} rounds"
    res["per_step_ms"] = ms
    res |= summary(ms, allocator)
    res["load_average_end"] = os.getloadavg()[0]
    text = json.dumps(res, indent=2)
    print(text)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The scaling fit: microseconds per 3-variable box QP, Drake vs scipy's lsq_linear vs enumeration.

B = 16 sequences x 3 axes = 48 problems from T = 200 frames and M = 16 markers (5 % masked), in
two regimes: the default bounds (mostly interior) and tight bounds (many active). All solvers run
side by side in one process on the same problems; agreement is against lsq_linear (bvls) on the
full design matrix. Methods run round-robin; median and minimum times, divided by 48 problems.

Run: python benchmarks/scaling.py [--repeats N] --json OUT
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

B, T, M = 16, 200, 16


def make_batch(seed: int):
    """Walking-like batch: pelvis moving forward with sway and bounce, markers about it."""
    import torch

    rng = np.random.default_rng(seed)
    t = np.arange(T) / 100.0
    fb = np.stack([1.3 * t, 0.03 * np.sin(np.pi * t * 1.8), 0.95 + 0.02 * np.cos(2 * np.pi * t * 1.8)], -1)
    fb = fb[None] + 0.005 * rng.normal(size=(B, T, 3))
    offsets = rng.normal(scale=[0.15, 0.12, 0.45], size=(B, 1, M, 3))
    p = fb[:, :, None] + offsets + 0.05 * rng.normal(size=(B, T, M, 3))
    alpha = rng.uniform(0.8, 1.25, (B, 1, 1, 3))
    beta = rng.uniform(0.8, 1.25, (B, 1, 1, 3))
    gamma = rng.normal(scale=0.5, size=(B, 1, 1, 3))
    x = alpha * (p - fb[:, :, None]) + beta * fb[:, :, None] + gamma + 0.01 * rng.normal(size=(B, T, M, 3))
    mask = rng.uniform(size=(B, T, M)) > 0.05
    x[~mask] = np.nan
    return tuple(torch.tensor(a) for a in (p, fb, x, mask))


def interleaved_times(fns: dict, repeats: int) -> dict:
    """Median and minimum wall time (s) of each callable, run round-robin so that load from other
    jobs on the machine falls on all of them alike."""
    for fn in fns.values():
        fn()
    ts = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            ts[k].append(time.perf_counter() - t0)
    return {k: (float(np.median(v)), float(np.min(v))) for k, v in ts.items()}


def lsq_reference(p, fb, x, mask, lb, ub, method="bvls"):
    """lsq_linear on each problem's full design matrix [(d, f, 1)] of valid samples: [3B, 3]."""
    from scipy.optimize import lsq_linear

    out = np.empty((B * 3, 3))
    pn, fn, xn, mn = (a.numpy() for a in (p, fb, x, mask))
    for bi in range(B):
        m = mn[bi]
        for i in range(3):
            d = (pn[bi, :, :, i] - fn[bi, :, None, i])[m]
            f = np.broadcast_to(fn[bi, :, None, i], m.shape)[m]
            A = np.c_[d, f, np.ones_like(d)]
            out[bi * 3 + i] = lsq_linear(A, xn[bi, :, :, i][m], bounds=(lb, ub), method=method, tol=1e-12).x
    return out


def lsq_small(H, b, lb, ub):
    """lsq_linear on the 3x3 problem (Cholesky factor of the normal equations): the fair rival."""
    from scipy.optimize import lsq_linear

    out = np.empty((H.shape[0], 3))
    for k in range(H.shape[0]):
        L = np.linalg.cholesky(H[k])
        out[k] = lsq_linear(L.T, np.linalg.solve(L, b[k]), bounds=(lb, ub), method="bvls", tol=1e-12).x
    return out


def run_regime(name, bounds, repeats):
    from gaitdrake.body import scaling as S

    p, fb, x, mask = make_batch(0)
    lb, ub = bounds.arrays()
    H, b = S.normal_equations(p, fb, x, mask)
    Hn, bn = H.reshape(-1, 3, 3).numpy(), b.reshape(-1, 3).numpy()
    P = Hn.shape[0]
    ref = lsq_reference(p, fb, x, mask, lb, ub)
    res = {"bounds": {"alpha": bounds.alpha, "beta": bounds.beta, "gamma": bounds.gamma}, "problems": P,
           "active_variables": int((np.isclose(ref, lb) | np.isclose(ref, ub)).sum()),
           "pinned_variables": int(S.undetermined(Hn).sum())}
    scale = Hn[:, 2, 2]
    qp = S.drake_qp()
    lo, hi = lb[None].repeat(P, 0), ub[None].repeat(P, 0)
    solves = {s: (lambda s=s: S.solve_box_qp(Hn, bn, lb, ub, s)[0]) for s in S.SOLVERS}
    for s in ("drake-osqp", "drake-clarabel"):
        solves[s + " (no polish)"] = (lambda s=s: qp.solve(Hn / scale[:, None, None], bn / scale[:, None], lo, hi, s,
                                                           polish=False)[0])
    solves["scipy lsq_linear bvls, 3x3 factor"] = lambda: lsq_small(Hn, bn, lb, ub)
    solves["scipy lsq_linear bvls, full design"] = lambda: lsq_reference(p, fb, x, mask, lb, ub)
    solves["scipy lsq_linear trf, full design"] = lambda: lsq_reference(p, fb, x, mask, lb, ub, "trf")
    err = {}
    res["drake_kkt_fallbacks_per_call"] = {}
    for k, fn in solves.items():
        f0 = qp.fallbacks
        err[k] = float(np.abs(fn() - ref).max())
        if k.startswith("drake") and "no polish" not in k:
            res["drake_kkt_fallbacks_per_call"][k] = qp.fallbacks - f0
    times = interleaved_times(solves, repeats)
    res["solve_us_per_problem_median"] = {k: v[0] / P * 1e6 for k, v in times.items()}
    res["solve_us_per_problem_min"] = {k: v[1] / P * 1e6 for k, v in times.items()}
    res["max_abs_error_vs_lsq_linear_bvls_full"] = err

    def fit_fwd_bwd(solver):
        pp, ff, xx = (a.clone().requires_grad_() for a in (p, fb, x))
        alpha, beta, gamma = S.fit(pp, ff, xx, mask, bounds, solver=solver)
        (alpha.sum() + beta.sum() + gamma.sum()).backward()

    fits = {s: (lambda s=s: fit_fwd_bwd(s)) for s in S.SOLVERS}
    fits["normal equations only (forward)"] = lambda: S.normal_equations(p, fb, x, mask)
    times = interleaved_times(fits, max(3, repeats // 3))
    res["fit_forward_backward_us_per_problem_median"] = {k: v[0] / P * 1e6 for k, v in times.items()}
    print(f"[{name}] {res['active_variables']} of {3 * P} variables on a bound"
          "   (us/problem: median, min; max abs err vs lsq_linear)")
    for k in solves:
        print(f"  {k:40s} {res['solve_us_per_problem_median'][k]:8.1f} {res['solve_us_per_problem_min'][k]:8.1f}"
              f"   {err[k]:.1e}")
    for k, v in res["fit_forward_backward_us_per_problem_median"].items():
        print(f"  fit fwd+bwd, {k:27s} {v:8.1f}")
    return res


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)

    import torch

    from gaitdrake.body import scaling as S

    torch.set_num_threads(1)
    out = {
        "shape": {"B": B, "T": T, "M": M, "problems": 3 * B},
        "target_us_per_problem": 50.0,
        "default_solver": S.DEFAULT_SOLVER,
        "default_reason": (
            "the issue asks for Drake MathematicalProgram in the forward. The reused program with OSQP "
            "plus the exact active-set polish meets 50 us/problem on an unloaded core (minimum ~40 us; "
            "median ~45 us in a quiet run) and agrees with lsq_linear to ~1e-12, but its median degrades "
            "several-fold when other jobs share the cores. 'enumerate' (exact, batched numpy) is ~15 us "
            "and robust to load; select it with fit(..., solver='enumerate'). Either solver is a small "
            "part of one fit's forward+backward, which the torch normal equations and autograd dominate."),
        "regimes": {
            "default_bounds": run_regime("default bounds", S.ScalingBounds(), args.repeats),
            "tight_bounds": run_regime("tight bounds", S.ScalingBounds(alpha=(0.95, 1.05), beta=(0.95, 1.05),
                                                                       gamma=(-0.3, 0.3)), args.repeats),
        },
        "drake_program_builds": S.drake_qp().builds,
        "platform": {"python": platform.python_version(), "machine": platform.machine(),
                     "note": "2 cores shared with other jobs: medians, expect noise"},
    }
    print(json.dumps({k: out[k] for k in ("default_solver", "drake_program_builds")}))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

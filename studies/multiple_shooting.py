"""Study: multiple shooting (Drake MathematicalProgram + SNOPT) against the library's Gauss-Newton
shooting window, on one tracking window of our own simulator's motion.

The problem is the tracking benchmark's short one (benchmarks/track.py): a PD-driven motion from
standing (tests/test_track.py's truth), tracked from a perturbed initial state with torques
that start from the damping feed-forward only (kp = 0), raw markers, no refinement. An exact fit
exists, so the marker RMSE measures the optimiser.

Multiple shooting: decision variables X_0..X_W [42] and U_0..U_{W−1} [15] (bounded by the torque
limits; X_0 by s0_q_bound / s0_v_bound around its guess); defect constraints X_{k+1} − f(X_k, U_k)
= 0 with the gradient [−A, −Bu, I] of the bridge's exact step Jacobians; the cost is the
window's tracking objective written on (X, U) (markers through MarkerKinematics' Jacobian,
torque, smoothness, squared power, the s0 prior) with the joint limits as bounds.
`iterations` × 10 is SNOPT's major-iteration limit (an SQP iteration linearises every defect
once, like one Gauss-Newton iteration, but SNOPT needs many more of them). Both methods report
the cost r·r of gaitdrake.track.gauss_newton.WindowProblem at their result, re-simulated from its
initial state and torques.

Run: .venv/bin/python studies/multiple_shooting.py [--steps 20] [--iterations 15] [--json OUT]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.solvers import IpoptSolver, MathematicalProgram, SnoptSolver, SolverOptions

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from gaitdrake.body.skeleton import MARKERS, MarkerKinematics  # noqa: E402
from gaitdrake.physics.bridge import Physics  # noqa: E402
from gaitdrake.track.gauss_newton import WindowProblem, gauss_newton_window  # noqa: E402
from gaitdrake.track.objective import CM2, Scaler  # noqa: E402
from gaitdrake.track.shooting import TrackConfig, marker_rmse, pd_warm_start  # noqa: E402
from test_track import pd_motion, perturbed_guess  # noqa: E402


def defect_function(physics):
    """The defect z = [x_k (42), u_k (15), x_{k+1} (42)] -> [42], for
    MathematicalProgram.AddConstraint: w ⊙ (x_{k+1} − f(x_k, u_k)) in double, and in AutoDiffXd
    with the gradient w ⊙ [−A, −Bu, I] ∂z from Physics.step_jacobians.

    Velocity rows are weighted by w = dt (m/s -> m): they hold contact-stiffness terms ~dt k/m,
    hundreds of times the position rows', which leave SNOPT's basis ill-conditioned.
    """
    L = physics.skeleton.layout
    nx, nu = L.nx, L.nu
    row = np.concatenate([np.ones(L.nq), np.full(L.nv, physics.skeleton.dt)])

    def defect(z):
        if z.dtype != object:
            with torch.no_grad():
                f = physics.step(torch.from_numpy(z[None, :nx]),
                                 torch.from_numpy(z[None, nx:nx + nu]))[0].numpy()
            return row * (z[nx + nu:] - f)
        v, G = ExtractValue(z).ravel(), ExtractGradient(z)
        f, A, Bu = physics.step_jacobians(v[None, :nx], v[None, nx:nx + nu])
        D = row[:, None] * np.hstack([-A[0], -Bu[0], np.eye(nx)])
        return InitializeAutoDiff(row * (v[nx + nu:] - f[0]), D @ G).ravel()
    return defect


def _marker_cost(fk, idx, meas_k, mask_k, weight):
    """weight · ‖p(q) − x_k‖² over the measured markers of frame k (raw markers), with its
    gradient in AutoDiffXd."""
    def cost(q):
        ad = q.dtype == object
        qv = ExtractValue(q).ravel() if ad else q
        p, Jp = fk.positions_and_jacobian(qv)
        r = p[idx][mask_k] - meas_k[mask_k]
        c = weight * float(np.sum(r * r))
        if not ad:
            return c
        g = 2 * weight * np.einsum("mc,mcq->q", r, Jp[idx][mask_k])
        return InitializeAutoDiff(np.array([c]), g[None] @ ExtractGradient(q))[0, 0]
    return cost


def _power_cost(lim, weight):
    """weight · Σ (u/τ_max · q̇)², z = [u (15), joint rates of the next state (15)]."""
    nu = lim.shape[0]

    def power(z):
        ad = z.dtype == object
        zv = ExtractValue(z).ravel() if ad else z
        a, b = zv[:nu] / lim, zv[nu:]
        c = weight * float(np.sum((a * b) ** 2))
        if not ad:
            return c
        g = np.concatenate([2 * weight * a * b * b / lim, 2 * weight * a * a * b])
        return InitializeAutoDiff(np.array([c]), g[None] @ ExtractGradient(z))[0, 0]
    return power


def build_program(physics, config, x_start, meas, mask, idx, bound):
    """The multiple-shooting program of one window (free initial state, no seam, raw markers).
    Returns (prog, X, U) with X [W+1, 42] and U [W, 15] its decision variables."""
    sk, L, cfg = physics.skeleton, physics.skeleton.layout, config
    W, nx, nu, nq = meas.shape[0] - 1, L.nx, L.nu, L.nq
    lim = sk.torque_limit
    prog = MathematicalProgram()
    X = prog.NewContinuousVariables(W + 1, nx, "x")
    U = prog.NewContinuousVariables(W, nu, "u")
    prog.AddBoundingBoxConstraint(x_start - bound, x_start + bound, X[0])
    for k in range(W):
        prog.AddBoundingBoxConstraint(-lim, lim, U[k])
    for k in range(1, W + 1):
        prog.AddBoundingBoxConstraint(sk.joint_lower, sk.joint_upper, X[k, L.joint_q])
    defect = defect_function(physics)
    for k in range(W):
        prog.AddConstraint(defect, np.zeros(nx), np.zeros(nx),
                           np.concatenate([X[k], U[k], X[k + 1]]), description=f"defect_{k}")
    fk = MarkerKinematics(sk)
    cm2 = cfg.w_marker / CM2 / max(1, int(mask.sum()))
    for k in range(W + 1):
        if mask[k].any():
            prog.AddCost(_marker_cost(fk, idx, meas[k], mask[k], cm2), X[k, :nq])
    D = np.diag(1.0 / lim ** 2)
    ct2, cs2 = cfg.w_torque / (W * nu), cfg.w_smooth / max(1, (W - 1) * nu)
    power = _power_cost(lim, cfg.w_power / (W * nu))
    for k in range(W):
        prog.AddQuadraticCost(2 * ct2 * D, np.zeros(nu), U[k])
        if k + 1 < W:
            prog.AddQuadraticCost(2 * cs2 * np.block([[D, -D], [-D, D]]), np.zeros(2 * nu),
                                  np.concatenate([U[k], U[k + 1]]))
        prog.AddCost(power, np.concatenate([U[k], X[k + 1, nq + L.joint_v]]))
    B2 = np.diag(cfg.w_s0 / nx / bound ** 2)
    prog.AddQuadraticCost(2 * B2, -2 * B2 @ x_start, X[0])
    return prog, X, U


def multiple_shooting_window(physics, config, x_start, u_init, meas, mask, idx):
    """Solve one window by SNOPT (IPOPT when SNOPT is unavailable) from the warm start u_init
    [W, 15]. Returns (X [W+1, 42] re-simulated from the optimal X_0 and U, U [W, 15], solved)."""
    lim = physics.skeleton.torque_limit
    bound = WindowProblem(physics, config, x_start, meas, mask, idx, Scaler(False), None, True,
                          None).bound
    prog, X, U = build_program(physics, config, x_start, meas, mask, idx, bound)
    guess = np.zeros(prog.num_vars())
    prog.SetDecisionVariableValueInVector(X, physics.simulate(x_start[None], u_init[None])[0].x,
                                          guess)
    prog.SetDecisionVariableValueInVector(U, u_init, guess)
    snopt = SnoptSolver()
    solver = snopt if snopt.available() and snopt.enabled() else IpoptSolver()
    options = SolverOptions()
    if solver is snopt:
        options.SetOption(snopt.solver_id(), "Major iterations limit", 10 * max(1, config.iterations))
        options.SetOption(snopt.solver_id(), "Major optimality tolerance", 1e-5)
        options.SetOption(snopt.solver_id(), "Superbasics limit", 5000)
    else:
        options.SetOption(solver.solver_id(), "max_iter", 10 * max(1, config.iterations))
    result = solver.Solve(prog, guess, options)
    U_opt = np.clip(result.GetSolution(U), -lim, lim)
    x0 = result.GetSolution(X[0])
    return physics.simulate(x0[None], U_opt[None])[0].x, U_opt, bool(result.is_success())


def window_cost(physics, config, x_start, meas, mask, idx, X, U) -> float:
    """The Gauss-Newton window's r·r at (X, U) (raw markers, free initial state)."""
    R = WindowProblem(physics, config, x_start, meas, mask, idx, Scaler(False), None, True, None)
    lim = physics.skeleton.torque_limit
    a = np.arctanh(np.clip((X[0] - x_start) / R.bound, -1 + 1e-12, 1 - 1e-12))
    w = np.arctanh(np.clip(U / lim, -1 + 1e-12, 1 - 1e-12)).ravel()
    r = R.residuals(X, np.concatenate([a, w]))[0]
    return float(r @ r)


def compare(physics, steps: int, iterations: int) -> dict:
    """Both methods on the same window; per method the marker RMSE (mm), the window cost, the
    seconds and whether it converged / SNOPT reported success."""
    truth = pd_motion(physics, steps)
    guess = perturbed_guess(truth, 0.01)
    meas = truth.markers
    mask = np.ones(meas.shape[:2], bool)
    idx = np.arange(len(MARKERS))
    config = TrackConfig(fit_scaling=False, kp=0.0, iterations=iterations, window=steps, overlap=0)
    u_init = pd_warm_start(physics, guess[0], guess, config.kp)
    out = {}
    for name in ("gauss-newton", "multiple-shooting"):
        t = time.perf_counter()
        if name == "gauss-newton":
            X, U, _, ok = gauss_newton_window(physics, config, guess[0], u_init, meas, mask, idx,
                                              Scaler(False), None, True, None)
        else:
            X, U, ok = multiple_shooting_window(physics, config, guess[0], u_init, meas, mask, idx)
        seconds = time.perf_counter() - t
        p = physics.markers(torch.from_numpy(X[:, :physics.skeleton.layout.nq])).numpy()
        out[name] = {"marker_rmse_mm": 1e3 * marker_rmse(p, meas, mask),
                     "cost": window_cost(physics, config, guess[0], meas, mask, idx, X, U),
                     "seconds": seconds, "converged": ok}
        print(f"{steps} steps  {name:18s} RMSE {out[name]['marker_rmse_mm']:.3f} mm  cost "
              f"{out[name]['cost']:.4g}  {seconds:.1f} s  converged={ok}", flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20, help="window length (physics steps)")
    ap.add_argument("--iterations", type=int, default=15,
                    help="Gauss-Newton iterations; SNOPT gets 10x as many major iterations")
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args(argv)
    with Physics(workers=0) as physics:
        result = compare(physics, args.steps, args.iterations)
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

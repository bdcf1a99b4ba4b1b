"""Differentiable box-constrained linear scaling of simulated markers to measured ones.

The seed's last decoder stage. Per batch element and per axis i in {x, y, z}, with fb the
floating base (pelvis):

    x_hat[t, j, i] = alpha_i (p_WM[t, j, i] - p_WFb[t, i]) + beta_i p_WFb[t, i] + gamma_i

where theta_i = (alpha_i, beta_i, gamma_i) minimises the squared error to the data x over the
valid (unmasked) samples, subject to a bounding box. Expanded, that is the 3-variable QP

    minimise  1/2 theta^T H theta - b^T theta   subject to  lb <= theta <= ub

with H = sum_w phi phi^T and b = sum_w phi x, phi = (p - p_fb, p_fb, 1): sufficient statistics,
so the problem is 3x3 whatever T and M. H and b are built with torch ops (autograd carries
them back to p_WM, p_WFb and x); `_BoxQP` maps (H, b) to theta.

Forward solvers (`fit(..., solver=...)`):
- "drake-osqp" / "drake-clarabel": one Drake MathematicalProgram (QuadraticCost +
  BoundingBoxConstraint), built lazily on first use and reused: every problem only updates the
  cost (`UpdateCoefficients`) and the bounds (`set_bounds`) and calls the solver. The solver's
  answer is then polished exactly: its active set is read off, the free variables are re-solved
  from the normal equations and the KKT conditions are checked (a failed check or a failed solve
  falls back to the enumeration below, counted in `drake_qp().fallbacks`).
- "enumerate": exact active-set enumeration, batched in numpy: all 27 (free / at lower / at
  upper)^3 candidates are solved, the infeasible ones dropped and the one of least cost kept.
  The optimum is always one of the candidates, so this is exact, not a heuristic.
The default is DEFAULT_SOLVER = "drake-osqp", the MathematicalProgram path the design asks for;
"enumerate" needs no Drake call and is the faster and steadier under load (benchmarks/scaling.py
times them side by side; figures in docs/performance.md). Either is a small part of a fit's
forward + backward, which the torch normal equations and their backward dominate.

Backward: implicit differentiation of the KKT conditions with the active set. A variable at a
bound (or pinned, below) has zero gradient; the free ones solve H_ff theta_f = b_f - H_fa theta_a.

Degenerate problems give finite, documented results (never NaN, in values or gradients). A
variable is *undetermined* when its regressor is (numerically) a linear combination of those
checked before it, in the order gamma (the constant), beta (p_fb), alpha (p - p_fb): its part
not explained by them is below DEGENERATE_RTOL of its energy. Undetermined variables are pinned
to their default (alpha = beta = 1, gamma = 0, clipped into the box) and the others are fitted
with them fixed. Hence: all samples masked -> (1, 1, 0); a pelvis that does not move on an axis
-> beta = 1 and gamma from the mean residual; markers with no spread about the pelvis on an
axis -> alpha = 1.
"""
from __future__ import annotations

import itertools
import threading
from dataclasses import dataclass

import numpy as np
import torch
from pydrake.solvers import ClarabelSolver, MathematicalProgram, OsqpSolver, SolverOptions
from torch import Tensor

from gaitdrake.errors import ConfigError, DataError

SOLVERS = ("drake-osqp", "drake-clarabel", "enumerate")
DEFAULT_SOLVER = "drake-osqp"

# Relative energy of a regressor left unexplained by the earlier ones below which its variable is
# undetermined. Rounding in the float64 sums sits near 1e-13 for T*M ~ 1e4; a real pelvis height
# trace (0.95 m +- 2 cm) sits near 2e-4, far above.
DEGENERATE_RTOL = 1e-9
_DEFAULT_THETA = np.array([1.0, 1.0, 0.0])
# A candidate (or the polished Drake answer) may leave its box by this fraction of the box width.
_FEAS_RTOL = 1e-9
# Drake's answer is taken as lying on a bound within this fraction of the box width.
ACTIVE_RTOL = 1e-6
# KKT multiplier sign check, relative to the problem's scale (H normalised by the sample count).
_KKT_RTOL = 1e-7

_PATTERNS = np.array(list(itertools.product((0, 1, 2), repeat=3)))  # 0 free, 1 lower, 2 upper


@dataclass(frozen=True)
class ScalingBounds:
    """Per-axis boxes for the scale factors; the same box serves x, y and z.

    alpha: marker spread about the pelvis (dimensionless). [0.5, 2] covers subjects half to twice
        the model's 1.75 m reference, the scaling it stands for.
    beta: pelvis trajectory (dimensionless). [0.5, 2] allows speed/stride mismatch of a factor 2.
    gamma: offset (m). +-5 m holds any lab origin within a typical capture volume.
    """

    alpha: tuple[float, float] = (0.5, 2.0)
    beta: tuple[float, float] = (0.5, 2.0)
    gamma: tuple[float, float] = (-5.0, 5.0)

    def __post_init__(self) -> None:
        for name in ("alpha", "beta", "gamma"):
            box = getattr(self, name)
            if len(box) != 2 or not all(np.isfinite(box)) or box[0] > box[1]:
                raise ConfigError(f"scaling bounds '{name}' must be finite (lo, hi) with lo <= hi, got {box}")

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds, each [3] in the order (alpha, beta, gamma)."""
        lo = np.array([self.alpha[0], self.beta[0], self.gamma[0]], dtype=np.float64)
        hi = np.array([self.alpha[1], self.beta[1], self.gamma[1]], dtype=np.float64)
        return lo, hi


def normal_equations(p_WM: Tensor, p_WFb: Tensor, x: Tensor, mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Sufficient statistics of the per-axis least-squares problems, in float64.

    p_WM: [B, T, M, 3] simulated marker positions (m); p_WFb: [B, T, 3] floating-base position (m);
    x: [B, T, M, 3] measured marker positions (m), any value (NaN too) where mask is False;
    mask: [B, T, M] bool, True = valid; None = valid wherever x is finite on all three axes.
    Returns H: [B, 3, 3, 3] (batch, axis, 3x3 Gram matrix of (p - p_fb, p_fb, 1)) and
    b: [B, 3, 3] (batch, axis, Gram vector against x). Masked samples contribute nothing to the
    values or to the gradients.
    """
    if p_WM.ndim != 4 or p_WM.shape[-1] != 3:
        raise ValueError(f"p_WM must be [B, T, M, 3], got {tuple(p_WM.shape)}")
    if x.shape != p_WM.shape:
        raise ValueError(f"x {tuple(x.shape)} must match p_WM {tuple(p_WM.shape)}")
    if p_WFb.shape != (p_WM.shape[0], p_WM.shape[1], 3):
        raise ValueError(f"p_WFb must be [B, T, 3] = {(p_WM.shape[0], p_WM.shape[1], 3)}, got {tuple(p_WFb.shape)}")
    if mask is None:
        mask = torch.isfinite(x).all(dim=-1)
    elif mask.shape != p_WM.shape[:3]:
        raise ValueError(f"mask must be [B, T, M] = {tuple(p_WM.shape[:3])}, got {tuple(mask.shape)}")
    m = mask.to(torch.bool)[..., None]
    zero = torch.zeros((), dtype=torch.float64)
    fb = p_WFb.to(torch.float64)
    # torch.where before any arithmetic: a NaN in a masked sample must not reach a product, or its
    # gradient would be NaN * 0 = NaN.
    d = torch.where(m, p_WM.to(torch.float64) - fb[:, :, None, :], zero)
    xs = torch.where(m, x.to(torch.float64), zero)
    n_t = m.to(torch.float64).sum(dim=2)  # [B, T, 1] valid markers per frame
    f = torch.where(n_t > 0, fb, zero)  # [B, T, 3]
    # The pelvis regressor is constant over markers, so its sums go through per-frame sums: half
    # the full-size [B, T, M, 3] work.
    d_t, x_t = d.sum(dim=2), xs.sum(dim=2)
    sdd, sdx = (d * d).sum(dim=(1, 2)), (d * xs).sum(dim=(1, 2))
    sd, sx = d_t.sum(dim=1), x_t.sum(dim=1)
    nf = n_t * f
    sf, sff = nf.sum(dim=1), (nf * f).sum(dim=1)
    sdf, sfx = (d_t * f).sum(dim=1), (x_t * f).sum(dim=1)
    n = n_t.sum(dim=1).expand(-1, 3)
    H = torch.stack(
        [torch.stack([sdd, sdf, sd], -1), torch.stack([sdf, sff, sf], -1), torch.stack([sd, sf, n], -1)], -2
    )
    b = torch.stack([sdx, sfx, sx], -1)
    return H, b


def undetermined(H: np.ndarray) -> np.ndarray:
    """Which variables the data cannot determine (see the module docstring).

    H: [P, 3, 3] Gram matrices (alpha, beta, gamma order). Returns [P, 3] bool, True = pinned.
    """
    P = H.shape[0]
    pinned = np.zeros((P, 3), dtype=bool)
    kept = np.zeros((P, 3), dtype=bool)
    eye = np.eye(3)
    for k in (2, 1, 0):
        # Schur complement of the kept block: the energy of regressor k orthogonal to the kept ones.
        both = kept[:, :, None] & kept[:, None, :]
        Hk = np.where(both, H, 0.0) + eye * (~kept)[:, None, :]
        h = np.where(kept, H[:, :, k], 0.0)
        schur = H[:, k, k] - np.einsum("pi,pi->p", h, np.linalg.solve(Hk, h[..., None])[..., 0])
        bad = ~(schur > DEGENERATE_RTOL * H[:, k, k])
        pinned[:, k] = bad
        kept[:, k] = ~bad
    return pinned


def _solve_fixed(H: np.ndarray, b: np.ndarray, fixed: np.ndarray, value: np.ndarray) -> np.ndarray:
    """theta with theta_a = value_a on the fixed set and H_ff theta_f = b_f - H_fa theta_a.

    H: [..., 3, 3], b: [..., 3], fixed: [..., 3] bool, value: [..., 3]. Returns [..., 3].
    """
    free = ~fixed
    M = np.where(free[..., :, None] & free[..., None, :], H, 0.0) + np.eye(3) * fixed[..., None, :]
    va = np.where(fixed, value, 0.0)
    rhs = np.where(fixed, value, b - np.einsum("...ij,...j->...i", H, va))
    return np.linalg.solve(M, rhs[..., None])[..., 0]


def _enumerate(H, b, lo, hi):
    """Exact box-QP solution by active-set enumeration.

    H: [P, 3, 3] PD on the non-pinned block, b: [P, 3], lo/hi: [P, 3] with lo == hi on pinned
    variables. Returns theta [P, 3] and its fixed (active) set [P, 3] bool.
    """
    pinned = lo == hi
    pat = _PATTERNS[:, None, :]  # [27, 1, 3]
    fixed = pinned[None] | (pat != 0)
    value = np.where(pat == 2, hi[None], lo[None])
    theta = _solve_fixed(H[None], b[None], fixed, value)  # [27, P, 3]
    tol = _FEAS_RTOL * np.maximum(hi - lo, 1.0)
    feasible = ((theta >= lo - tol) & (theta <= hi + tol)).all(-1)
    # Cost relative to the unconstrained (all-free, unclipped) candidate as a quadratic in the
    # difference: no cancellation between large terms of the cost itself.
    unconstrained = theta[0]
    theta = np.clip(theta, lo, hi)
    delta = theta - unconstrained
    cost = 0.5 * np.einsum("kpi,pij,kpj->kp", delta, H, delta)
    best = np.argmin(np.where(feasible, cost, np.inf), axis=0)
    idx = np.arange(H.shape[0])
    return theta[best, idx], fixed[best, idx]


class DrakeBoxQP:
    """The reused Drake program: 3 variables, one QuadraticCost, one BoundingBoxConstraint.

    Built once per process (see `drake_qp()`); `solve` only updates coefficients and bounds.
    `builds` counts program constructions, `solves` solver calls and `fallbacks` problems whose
    solver answer failed the KKT check (or the solve itself) and were enumerated instead.
    Not re-entrant: calls are serialised by a lock.
    """

    def __init__(self) -> None:
        self.prog = MathematicalProgram()
        self.theta = self.prog.NewContinuousVariables(3, "theta")
        self.cost = self.prog.AddQuadraticCost(np.eye(3), np.zeros(3), self.theta, is_convex=True)
        self.box = self.prog.AddBoundingBoxConstraint(-np.ones(3), np.ones(3), self.theta)
        self._solvers: dict[str, tuple[object, object]] = {}
        self._lock = threading.Lock()
        self.builds = 1
        self.solves = 0
        self.fallbacks = 0

    def _solver(self, name: str):
        if name not in self._solvers:
            options = SolverOptions()
            if name == "drake-osqp":
                solver = OsqpSolver()
                # OSQP's own polishing is off because it prints to stdout on every interior solution
                # ("Polishing not needed"); our exact polish below does the same job.
                for key, val in (("eps_abs", 1e-10), ("eps_rel", 1e-10), ("polishing", 0), ("verbose", 0)):
                    options.SetOption(solver.solver_id(), key, val)
            elif name == "drake-clarabel":
                solver = ClarabelSolver()
                # Its defaults (and 1e-10 gaps) leave 1e-5 errors at active bounds, enough to misread
                # the active set; these reach ~1e-9 in ~10 iterations.
                for key, val in (("tol_gap_abs", 1e-12), ("tol_gap_rel", 1e-12), ("tol_feas", 1e-12),
                                 ("tol_ktratio", 1e-10)):
                    options.SetOption(solver.solver_id(), key, val)
            else:
                raise ConfigError(f"unknown Drake solver '{name}', expected one of {SOLVERS[:2]}")
            if not (solver.available() and solver.enabled()):
                raise ConfigError(f"{name} is not available in this Drake build")
            self._solvers[name] = (solver, options)
        return self._solvers[name]

    def solve(self, H: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray, name: str = "drake-osqp",
              polish: bool = True):
        """Solve P problems one after the other with the reused program.

        H: [P, 3, 3] (normalised: same minimiser), b: [P, 3], lo/hi: [P, 3] (equal on pinned vars).
        Returns theta [P, 3] and the fixed set [P, 3] bool. polish=False returns the solver's raw
        answer (its fixed set read off within ACTIVE_RTOL), for measuring the solver alone.
        """
        solver, options = self._solver(name)
        P = H.shape[0]
        raw = np.empty((P, 3))
        ok = np.ones(P, dtype=bool)
        with self._lock:
            cost, box, theta = self.cost.evaluator(), self.box.evaluator(), self.theta
            for p in range(P):
                cost.UpdateCoefficients(H[p], -b[p], 0.0, is_convex=True)
                box.set_bounds(lo[p], hi[p])
                result = solver.Solve(self.prog, None, options)
                ok[p] = result.is_success()
                raw[p] = result.GetSolution(theta)
            self.solves += P
        width = hi - lo
        tol = ACTIVE_RTOL * np.maximum(width, 1e-300)
        at_lo = (raw <= lo + tol) | (width == 0)
        at_hi = (raw >= hi - tol) & ~at_lo
        fixed = at_lo | at_hi
        if not polish:
            return raw, fixed
        try:
            theta = _solve_fixed(H, b, fixed, np.where(at_hi, hi, lo))
        except np.linalg.LinAlgError:
            theta = raw.copy()
            ok[:] = False
        grad = np.einsum("pij,pj->pi", H, theta) - b
        gtol = _KKT_RTOL * (np.abs(H).max(axis=(1, 2)) * np.maximum(np.abs(theta).max(-1), 1.0) + np.abs(b).max(-1))
        ftol = _FEAS_RTOL * np.maximum(width, 1.0)
        good = ok & ((theta >= lo - ftol) & (theta <= hi + ftol)).all(-1)
        good &= ~(at_lo & (grad < -gtol[:, None]) & (width > 0)).any(-1)
        good &= ~(at_hi & (grad > gtol[:, None]) & (width > 0)).any(-1)
        if not good.all():
            bad = ~good
            theta[bad], fixed[bad] = _enumerate(H[bad], b[bad], lo[bad], hi[bad])
            self.fallbacks += int(bad.sum())
        return np.clip(theta, lo, hi), fixed


_DRAKE_QP: DrakeBoxQP | None = None
_DRAKE_QP_LOCK = threading.Lock()


def drake_qp() -> DrakeBoxQP:
    """The process-wide DrakeBoxQP, built on first call (never at import)."""
    global _DRAKE_QP
    with _DRAKE_QP_LOCK:
        if _DRAKE_QP is None:
            _DRAKE_QP = DrakeBoxQP()
        return _DRAKE_QP


def solve_box_qp(H: np.ndarray, b: np.ndarray, lb: np.ndarray, ub: np.ndarray, solver: str = DEFAULT_SOLVER):
    """min 1/2 theta^T H theta - b^T theta s.t. lb <= theta <= ub, with degenerate variables pinned.

    H: [P, 3, 3] PSD, b: [P, 3], lb/ub: [3] or [P, 3]. Returns theta [P, 3], fixed [P, 3] bool
    (at a bound or pinned: zero gradient) and pinned [P, 3] bool (undetermined, see module doc).
    """
    if solver not in SOLVERS:
        raise ConfigError(f"unknown scaling solver '{solver}', expected one of {SOLVERS}")
    H = np.asarray(H, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    P = H.shape[0]
    lb = np.broadcast_to(np.asarray(lb, dtype=np.float64), (P, 3))
    ub = np.broadcast_to(np.asarray(ub, dtype=np.float64), (P, 3))
    pinned = undetermined(H)
    default = np.clip(_DEFAULT_THETA, lb, ub)
    lo = np.where(pinned, default, lb)
    hi = np.where(pinned, default, ub)
    # Dividing by the sample count leaves the minimiser unchanged and puts H near O(1) for the
    # solvers' absolute tolerances.
    scale = np.maximum(H[:, 2, 2], 1.0)
    Hn, bn = H / scale[:, None, None], b / scale[:, None]
    if solver == "enumerate":
        theta, fixed = _enumerate(Hn, bn, lo, hi)
    else:
        theta, fixed = drake_qp().solve(Hn, bn, lo, hi, solver)
    return theta, fixed | pinned, pinned


class _BoxQP(torch.autograd.Function):
    """(H [P, 3, 3], b [P, 3]) -> theta [P, 3], float64; backward by the KKT implicit function."""

    @staticmethod
    def forward(ctx, H: Tensor, b: Tensor, lb: np.ndarray, ub: np.ndarray, solver: str) -> Tensor:
        theta, fixed, _ = solve_box_qp(H.detach().cpu().numpy(), b.detach().cpu().numpy(), lb, ub, solver)
        theta_t = torch.from_numpy(theta).to(H)
        fixed_t = torch.from_numpy(fixed).to(H.device)
        ctx.save_for_backward(H, theta_t, fixed_t)
        return theta_t

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_theta: Tensor):
        H, theta, fixed = ctx.saved_tensors
        free = ~fixed
        # blockdiag(H_ff, I_aa)^-1 (g * free) = (H_ff^-1 g_f, 0): dL/db = v, dL/dH = -v theta^T.
        M = torch.where(free[:, :, None] & free[:, None, :], H, torch.zeros((), dtype=H.dtype))
        M = M + torch.diag_embed(fixed.to(H.dtype))
        v = torch.linalg.solve(M, torch.where(free, grad_theta, torch.zeros((), dtype=H.dtype)))
        return -v[:, :, None] * theta[:, None, :], v, None, None, None


def fit(p_WM: Tensor, p_WFb: Tensor, x: Tensor, mask: Tensor | None = None,
        bounds: ScalingBounds = ScalingBounds(), solver: str = DEFAULT_SOLVER) -> tuple[Tensor, Tensor, Tensor]:
    """Box-constrained least-squares scale factors of simulated markers to data, differentiable.

    p_WM: [B, T, M, 3] simulated marker positions (m); p_WFb: [B, T, 3] floating-base (pelvis)
    position (m); x: [B, T, M, 3] measured markers (m), anything (NaN, zeros) where mask is False;
    mask: [B, T, M] bool, True = valid (None: valid where x is finite); bounds: the box.
    solver: "drake-osqp" (default, the reused Drake MathematicalProgram solved by OSQP, then
    polished exactly on its active set), "drake-clarabel", or "enumerate" (exact active-set
    enumeration, batched numpy, no Drake call). All three give the same answer to ~1e-12.
    Raises DataError if a valid sample holds a non-finite value (a diverged rollout, say), rather
    than hide it behind the degenerate defaults.
    Returns alpha (dimensionless), beta (dimensionless), gamma (m): each [B, 3] (x, y, z), in
    float64 (the physics boundary's dtype), with gradients to p_WM, p_WFb and x.
    """
    H, b = normal_equations(p_WM, p_WFb, x, mask)
    B = H.shape[0]
    finite = torch.isfinite(H.detach()).all(dim=(1, 2, 3)) & torch.isfinite(b.detach()).all(dim=(1, 2))
    if not finite.all():
        bad = torch.nonzero(~finite).flatten().tolist()
        raise DataError(f"scaling fit: non-finite p_WM, p_WFb or x at valid (mask True) samples in batch "
                        f"element(s) {bad}")
    lb, ub = bounds.arrays()
    theta = _BoxQP.apply(H.reshape(B * 3, 3, 3), b.reshape(B * 3, 3), lb, ub, solver).reshape(B, 3, 3)
    return theta[..., 0], theta[..., 1], theta[..., 2]


def apply(p_WM: Tensor, p_WFb: Tensor, alpha: Tensor, beta: Tensor, gamma: Tensor) -> Tensor:
    """x_hat = alpha (p_WM - p_WFb) + beta p_WFb + gamma, per axis.

    p_WM: [B, T, M, 3] (m); p_WFb: [B, T, 3] (m); alpha, beta: [B, 3]; gamma: [B, 3] (m).
    Returns x_hat: [B, T, M, 3] scaled marker positions (m).
    """
    fb = p_WFb[:, :, None, :]
    return alpha[:, None, None, :] * (p_WM - fb) + beta[:, None, None, :] * fb + gamma[:, None, None, :]

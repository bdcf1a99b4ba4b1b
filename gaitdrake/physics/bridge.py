"""The Drake↔torch bridge: the skeleton's discrete SAP contact dynamics as batched torch ops.

`Physics.step(x [B, 42], u [B, 15]) -> x_next [B, 42]` is one time step of Drake's discrete
MultibodyPlant (SAP, point contact, dt = 5 ms by default) in float64. Its backward is the exact
vector-Jacobian product gᵀ[A, Bu] with A = ∂x_next/∂x, Bu = ∂x_next/∂u, computed only when a
gradient is needed (otherwise the cheaper double path runs), and by default after the step has
returned (pipelined, below).

How the exact Jacobian is obtained (benchmarks/step.py for the costs):
- Drake takes the step in double; the Jacobian then follows from SAP's optimality conditions by
  the implicit function theorem (gaitdrake.physics.sap_ift), with SAP's contact and joint-limit
  model reproduced and checked against Drake's own impulses every step. AutoDiffXd
  differentiates only the inverse dynamics; the contact-Jacobian and mass-matrix derivatives
  are closed-form (gaitdrake.physics.tree_derivatives). It equals Drake's fully seeded
  AutoDiffXd Jacobian (tests/test_sap_ift.py); an element it does not model (two feet touching)
  falls back to that AutoDiffXd step.
- The work is shared by this process and persistent worker processes
  (gaitdrake.physics.pool.WorkerPool), one process per core, the workers started with mimalloc
  preloaded (AutoDiffXd allocates per operation). Differentiable steps are pipelined
  (gaitdrake.physics.pipeline): this process takes the double steps and the workers compute their
  Jacobians meanwhile, which the backward pass collects (alone, this process computes them in
  the backward pass, several steps per call). Other calls split the batch, this process
  computing its share while the workers compute theirs rather than waiting idle.

Divergence (non-finite values, penetration > 5 cm, joint rates > 50 rad/s, pelvis speed
> 20 m/s or pelvis angular speed > 50 rad/s) raises DivergenceError("step t, batch element b:
…"); the bounds are documented in gaitdrake.physics.engine.

State and torque layout: gaitdrake.body.skeleton (x = [q (21), v (21)], u in JOINTS order).
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass

import numpy as np
import torch

from gaitdrake.physics.engine import Engine
from gaitdrake.physics.pipeline import JacobianPipeline
from gaitdrake.physics.pool import SPIN_S, WorkerPool, check_allocator
from gaitdrake.io.records import Rollout
from gaitdrake.body.skeleton import GRAVITY, MARKERS, Subject, load


# Pipelined, this process takes every double step (about a third of an element's step and
# Jacobian on one core), so a rollout takes at least B double steps a step whatever the number
# of workers; split in lock-step, a step costs about (step + Jacobian) x B / n plus a reply.
# By the per-element costs of benchmarks/step.py the pipeline is ahead up to 3 processes and
# lock-step from 4 on.
PIPELINE_MAX_PROCESSES = 3


class _LinearizedStep(torch.autograd.Function):
    """(x [B, 42], u [B, 15]) -> x_next [B, 42], already computed by the engine together with
    its Jacobians A [B, 42, 42] and Bu [B, 42, 15]: backward is gᵀA, gᵀBu.

    The products run in numpy's single-threaded einsum: torch's batched matmul would wake its
    intra-op thread pool, whose spinning threads take cores from the workers."""

    @staticmethod
    def forward(ctx, x, u, x_next, A, Bu):
        ctx.A, ctx.Bu = A, Bu
        return torch.from_numpy(x_next)

    @staticmethod
    def backward(ctx, g):
        return (*_vjp(ctx, g, ctx.A, ctx.Bu), None, None, None)


class _PipelinedStep(torch.autograd.Function):
    """(x [B, 42], u [B, 15]) -> x_next [B, 42] from the engine's double step; A and Bu come
    from a gaitdrake.physics.pipeline.Ticket, computed meanwhile, and are collected in backward."""

    @staticmethod
    def forward(ctx, x, u, x_next, ticket):
        ctx.ticket = ticket
        return torch.from_numpy(x_next)

    @staticmethod
    def backward(ctx, g):
        return (*_vjp(ctx, g, *ctx.ticket.jacobians()), None, None)


def _vjp(ctx, g, A, Bu):
    """(gᵀA, gᵀBu) for the inputs that need them (None for the others)."""
    g = g.detach().numpy()
    gx = torch.from_numpy(np.einsum("bi,bij->bj", g, A)) if ctx.needs_input_grad[0] else None
    gu = torch.from_numpy(np.einsum("bi,bij->bj", g, Bu)) if ctx.needs_input_grad[1] else None
    return gx, gu


class _MarkerFunction(torch.autograd.Function):
    """q [B, 21] -> p_WM [B, 20, 3] (with com: + p_WCcm, [B, 21, 3]); backward from the
    analytic Jacobian [B, 20 (21), 3, 21]."""

    @staticmethod
    def forward(ctx, q, engine, com):
        p, J = engine.markers(q.detach().numpy(), True, com)
        ctx.J = J
        return torch.from_numpy(p)

    @staticmethod
    def backward(ctx, g):
        return torch.from_numpy(np.einsum("bmk,bmkj->bj", g.detach().numpy(), ctx.J)), None, None


def _as_batch(a, width: int, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != width or a.shape[0] == 0:
        raise ValueError(f"{name} must have shape [B, {width}] with B >= 1, got {list(a.shape)}")
    return np.ascontiguousarray(a)


@dataclass(frozen=True)
class Tuning:
    """Settings of a Physics that only tests and benchmarks change (Physics.tuned); the defaults
    are what Physics(subject, dt, workers) uses.

    gravity_m_s2: magnitude of gravity along −z (m/s²; tests of conservation laws set 0). The
    Physics's `skeleton` keeps standard gravity.
    allocator: the worker processes' malloc, one of gaitdrake.physics.pool.ALLOCATORS
    ("mimalloc" falls back to "glibc-tuned" when not installed); results are bit-identical
    whichever it is.
    spin_ms: how long (ms) this process and each worker poll for their next message before
    blocking in a read (gaitdrake.physics.pool.SPIN_S); 0 blocks at once.
    pipeline: True defers differentiable steps' Jacobians (gaitdrake.physics.pipeline): the
    workers compute them meanwhile and this process in the backward pass (alone: this process in
    the backward pass, several steps per call). False computes each step's Jacobian in its
    forward pass, split over the processes. None: True up to PIPELINE_MAX_PROCESSES processes.
    """

    gravity_m_s2: float = GRAVITY
    allocator: str = "mimalloc"
    spin_ms: float = 1e3 * SPIN_S
    pipeline: bool | None = None

    def __post_init__(self):
        check_allocator(self.allocator)
        if not self.spin_ms >= 0:
            raise ValueError(f"spin_ms must be >= 0 (ms), got {self.spin_ms}")


def chunk_sizes(B: int, cost: np.ndarray) -> np.ndarray:
    """Sizes [min(len(cost), B)] of contiguous chunks of a batch of B elements, summing to B,
    in proportion to each process's speed 1 / cost (cost: seconds per element of each process,
    this one first), at least one element each."""
    n = min(len(cost), B)
    share = (1.0 / cost[:n]) / (1.0 / cost[:n]).sum() * B
    sizes = np.maximum(np.floor(share).astype(int), 1)
    while sizes.sum() > B:
        sizes[np.argmax(sizes)] -= 1
    while sizes.sum() < B:
        sizes[np.argmax(share - sizes)] += 1
    return sizes


class Physics:
    """Drake discrete SAP plant of one subject as torch ops (float64).

    subject, dt (s): the simulated body and time step. workers: how many processes share the
    work, this one and workers − 1 worker processes (None = one per core; 0 or 1 = this
    process alone, no subprocesses); a batch that is split goes in proportion to each
    process's measured speed. Differentiable steps return after the double step and their
    Jacobians are computed meanwhile by the workers, or in the backward pass (up to
    PIPELINE_MAX_PROCESSES processes; beyond, each step's Jacobian is split over the processes
    in its forward pass). A failure while computing a deferred Jacobian (e.g. a dead worker) is
    raised by the backward pass. Physics.tuned(Tuning(...), ...) builds one with the settings
    only tests and benchmarks change.
    `skeleton` is the double-precision skeleton (gaitdrake.body.skeleton.load(subject, dt)),
    with standard gravity.
    Use as a context manager or call close(); workers also stop at garbage collection and exit.
    An interrupt (Ctrl-C) or a dead worker stops the whole pool: later calls raise RuntimeError,
    make a new Physics. A DivergenceError leaves the pool usable.
    """

    def __init__(self, subject: Subject = Subject(), dt: float = 0.005, workers: int | None = None):
        self._start(subject, dt, workers, Tuning())

    @classmethod
    def tuned(cls, tuning: Tuning, subject: Subject = Subject(), dt: float = 0.005,
              workers: int | None = None) -> "Physics":
        """A Physics(subject, dt, workers) with the test and benchmark settings `tuning`."""
        physics = cls.__new__(cls)
        physics._start(subject, dt, workers, tuning)
        return physics

    def _start(self, subject: Subject, dt: float, workers: int | None, tuning: Tuning) -> None:
        n = (os.cpu_count() or 1) if workers is None else int(workers)
        if n < 0:
            raise ValueError(f"workers must be None or >= 0, got {workers}")
        self._skeleton = load(subject, dt)
        self._subject, self._dt = subject, dt
        args = (subject, dt, float(tuning.gravity_m_s2))
        self._local = Engine(*args)  # in-process: markers, its share of the batch, or all of it
        # n processes share a batch: this one and n - 1 workers (the caller would only wait).
        self._pool = (WorkerPool(n - 1, args, tuning.allocator, 1e-3 * tuning.spin_ms)
                      if n > 1 else None)
        self._allocator = self._pool.allocator if self._pool is not None else "in-process"
        self._workers = n if n > 1 else 1
        # Seconds per batch element of each process (this one first), smoothed: the batch is
        # split in proportion to speed, e.g. when this process's malloc is slower than the
        # workers' mimalloc. Results do not depend on the split.
        self._cost = np.ones(self._workers)
        pipeline = tuning.pipeline
        if pipeline is None:
            pipeline = self._workers <= PIPELINE_MAX_PROCESSES
        self._pipeline = JacobianPipeline(self._pool, self._local) if pipeline else None
        self._closed = False

    # ------------------------------------------------------------------ read-only views
    @property
    def subject(self) -> Subject:
        return self._subject

    @property
    def dt(self) -> float:
        """Time step (s)."""
        return self._dt

    @property
    def skeleton(self):
        """The gaitdrake.body.skeleton.Skeleton of subject and dt (standard gravity)."""
        return self._skeleton

    @property
    def workers(self) -> int:
        """Processes sharing the work, this one included (1 when in-process)."""
        return self._workers

    @property
    def allocator(self) -> str:
        """The worker processes' malloc (gaitdrake.physics.pool.ALLOCATORS), "in-process" without
        workers (then it is the process's own)."""
        return self._allocator

    @property
    def worker_pids(self) -> list[int]:
        """PIDs of the worker processes ([] when in-process or closed)."""
        return list(self._pool.pids) if self._pool is not None else []

    @property
    def pipelined(self) -> bool:
        """Whether differentiable steps defer their Jacobians (gaitdrake.physics.pipeline)."""
        return self._pipeline is not None

    def stats(self) -> dict[str, int]:
        """Counts of the deferred Jacobians (all 0 when not pipelined): batch elements computed
        by this process ("computed_here") and by the workers ("computed_by_workers"), steps
        whose Jacobians are queued or in flight ("pending"), and entries kept beyond those
        ("retained": computed but not yet used by a backward pass, or replies of dropped jobs
        still to come)."""
        p = self._pipeline
        if p is None:
            return {"computed_here": 0, "computed_by_workers": 0, "pending": 0, "retained": 0}
        return {"computed_here": p.stats["local"], "computed_by_workers": p.stats["workers"],
                "pending": p.pending, "retained": p.retained}

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        """Stop the worker processes (idempotent)."""
        if self._pool is not None:
            self._pool.close()
            self._pool = None
        self._pipeline = None
        self._closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    # ------------------------------------------------------------------ dispatch
    def _run_jacobians(self, x: np.ndarray, u: np.ndarray, t: int, contacts: bool = False):
        x = _as_batch(x, self._local.layout.nx, "x")
        u = _as_batch(u, self._local.layout.nu, "u")
        if x.shape[0] != u.shape[0]:
            raise ValueError(f"x has {x.shape[0]} batch elements but u has {u.shape[0]}")
        return self._run_engine("jacobians", x, u, t, contacts)

    def _run_engine(self, method, x, u, *args):
        """Engine.<method>(x, u, *args, offset) over the batch: in-process, or split into
        contiguous chunks over this process and the workers and concatenated back."""
        if self._closed:
            raise RuntimeError("Physics is closed")
        B = x.shape[0]
        if self._pool is None or B <= 1:
            return getattr(self._local, method)(x, u, *args, 0)
        if self._pipeline is not None:
            self._pipeline.drain()  # the pipes must be free of pipelined replies
        bounds = np.concatenate([[0], np.cumsum(chunk_sizes(B, self._cost))])
        chunks = [(x[lo:hi], u[lo:hi], *args, int(lo)) for lo, hi in zip(bounds[:-1], bounds[1:])]
        start = time.perf_counter()
        parts = self._pool.map(method, chunks[1:],
                               local=lambda: getattr(self._local, method)(*chunks[0]))
        wall = time.perf_counter() - start
        seconds = np.array(self._pool.seconds)
        # A worker's result also has to cross its pipe: the time after the slowest compute.
        seconds[1:] += max(0.0, wall - seconds.max())
        n = len(chunks)
        self._cost[:n] = 0.7 * self._cost[:n] + 0.3 * seconds / np.diff(bounds)
        if isinstance(parts[0], tuple):
            return tuple(np.concatenate([p[i] for p in parts]) for i in range(len(parts[0])))
        return np.concatenate(parts)

    def _tensors(self, x, u):
        x = torch.as_tensor(x, dtype=torch.float64)
        u = torch.as_tensor(u, dtype=torch.float64)
        L = self._local.layout
        if x.ndim != 2 or x.shape[1] != L.nx or x.shape[0] == 0:
            raise ValueError(f"x must have shape [B, {L.nx}] with B >= 1, got {list(x.shape)}")
        if u.ndim != 2 or u.shape[1] != L.nu or u.shape[0] != x.shape[0]:
            raise ValueError(f"u must have shape [{x.shape[0]}, {L.nu}], got {list(u.shape)}")
        return x, u

    # ------------------------------------------------------------------ public API
    def step(self, x: torch.Tensor, u: torch.Tensor, *, t: int = 0) -> torch.Tensor:
        """x: [B, 42] state, u: [B, 15] torques (N m) -> x_next [B, 42] (float64).

        Differentiable: backward is the exact VJP gᵀ[A, Bu] (the Jacobians are computed only
        when grad is needed; the gradient-free double path otherwise, whose x_next agrees to
        rounding). Inputs of another float dtype are cast to float64. Raises DivergenceError
        naming step t and element b."""
        return self._step(x, u, t, contacts=False)

    def step_with_contacts(self, x: torch.Tensor, u: torch.Tensor, *, t: int = 0
                           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Same as step, plus contact_force [B, 8, 3] (N, on each foot sphere from the ground,
        world frame) and contact_point [B, 8, 3] (m, NaN when not in contact), detached.
        Sphere order = skeleton.foot_spheres. The contacts are those of this step (from x, u)."""
        return self._step(x, u, t, contacts=True)

    def _step(self, x, u, t: int, contacts: bool):
        x, u = self._tensors(x, u)
        xn = np.ascontiguousarray(x.detach().numpy())
        un = np.ascontiguousarray(u.detach().numpy())
        grad = torch.is_grad_enabled() and (x.requires_grad or u.requires_grad)
        if grad and self._pipeline is not None:
            # Copies: the job keeps its inputs until its Jacobian is computed.
            xn, un = xn.copy(), un.copy()
            x_next, force, point, ground_only = self._local.forward(xn, un, t, 0)
            ticket = self._pipeline.submit(xn, un, x_next.copy(), force.copy(), point.copy(),
                                           ground_only, t)
            x_next = _PipelinedStep.apply(x, u, x_next, ticket)
            rest = (force, point)
        elif grad:
            out = self._run_engine("jacobians", xn, un, t, contacts)
            x_next = _LinearizedStep.apply(x, u, *out[:3])
            rest = out[3:]
        else:
            out = self._run_engine("step", xn, un, t, contacts)
            x_next, rest = torch.from_numpy(out[0] if contacts else out), out[1:] if contacts else ()
        if not contacts:
            return x_next
        return x_next, torch.from_numpy(rest[0]), torch.from_numpy(rest[1])

    def markers(self, q: torch.Tensor) -> torch.Tensor:
        """q: [B, 21] -> p_WM [B, 20, 3] (m), MARKERS order, exact gradient (analytic Jacobian)."""
        return self._markers(q, False)

    def markers_and_com(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """q: [B, 21] -> (p_WM [B, 20, 3], p_WCcm [B, 3]) (m): the markers and the whole-body
        centre of mass, both with exact gradients, in one pass."""
        p = self._markers(q, True)
        return p[:, :-1], p[:, -1]

    def _markers(self, q, com: bool) -> torch.Tensor:
        q = torch.as_tensor(q, dtype=torch.float64)
        nq = self._local.layout.nq
        if q.ndim != 2 or q.shape[1] != nq:
            raise ValueError(f"q must have shape [B, {nq}], got {list(q.shape)}")
        if not torch.isfinite(q).all():
            b = int(torch.nonzero(~torch.isfinite(q))[0, 0])
            raise ValueError(f"markers: non-finite q in batch element {b}")
        if torch.is_grad_enabled() and q.requires_grad:
            return _MarkerFunction.apply(q, self._local, com)
        return torch.from_numpy(self._local.markers(q.numpy(), False, com))

    def step_array(self, x: np.ndarray, u: np.ndarray, *, t: int = 0) -> np.ndarray:
        """Gradient-free step on arrays: x [B, 42], u [B, 15] (N m) -> x_next [B, 42].
        The double path of `step` without torch; raises DivergenceError naming step t."""
        L = self._local.layout
        return self._run_engine("step", _as_batch(x, L.nx, "x"), _as_batch(u, L.nu, "u"), t, False)

    def step_jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x [B, 42], u [B, 15] -> (x_next [B, 42], A = ∂x_next/∂x [B, 42, 42],
        Bu = ∂x_next/∂u [B, 42, 15])."""
        return self._run_jacobians(x, u, 0)

    def simulate(self, x0: np.ndarray, u: np.ndarray) -> list[Rollout]:
        """Gradient-free: x0 [B, 42], u [B, T, 15] (N m) -> one Rollout per element (states,
        torques, contact forces/points, markers p_WM, dt, subject). One round trip per worker."""
        L = self._local.layout
        x0 = _as_batch(x0, L.nx, "x0")
        u = np.ascontiguousarray(np.asarray(u, dtype=np.float64))
        if u.ndim != 3 or u.shape[0] != x0.shape[0] or u.shape[2] != L.nu:
            raise ValueError(f"u must have shape [{x0.shape[0]}, T, {L.nu}], got {list(u.shape)}")
        B = x0.shape[0]
        xs, force, point, markers = self._run_engine("simulate", x0, u)
        return [Rollout(x=xs[b], u=u[b].copy(), contact_force=force[b], contact_point=point[b],
                        markers=markers[b], dt=self.dt, height_m=self.subject.height_m,
                        mass_kg=self.subject.mass_kg, marker_names=MARKERS)
                for b in range(B)]

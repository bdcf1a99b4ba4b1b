"""Pipelined step Jacobians: a rollout runs ahead on double steps while the worker processes
compute the exact Jacobians of the steps already taken; the backward pass collects them.

Why: a differentiable step's value needs only Drake's double step, about a third of the cost
of step and Jacobian; its Jacobian (the implicit function theorem on SAP's optimality
conditions, with a fixed cost per call) is needed only by the backward pass. Split step by
step over processes (gaitdrake.physics.bridge.Tuning(pipeline=False)), every step waits for the
slower of the processes and then for a reply (benchmarks/step.py compares the two).
Pipelined, nobody waits for anybody until the backward pass:
  - this process takes every double step (the rollout's critical path) and queues a job per
    step: its x, u and what the double step found (x_next, contact forces and points);
  - each worker is kept `depth` batches ahead, the oldest queued jobs first, several steps per
    batch (which also spreads the per-call cost);
  - in the backward pass the steps' Jacobians are needed newest first: this process computes
    the newest queued jobs itself while the workers go on with the oldest, until they meet.
Every element's Jacobian is computed by the same code from the same inputs as in
Engine.jacobians, so results are bit-identical to the eager path whoever computes them.

A job whose ticket dies unused (its graph freed without a backward pass) is dropped: not
computed if still queued, its reply discarded if in flight.
"""
from __future__ import annotations

from collections import deque

import numpy as np

from gaitdrake.errors import DivergenceError

# Elements per batch, sent to a worker or computed here in the backward pass (2 steps of a
# B = 16 rollout): larger batches spread the fixed cost of a call; smaller ones let this process
# service the workers sooner.
BATCH_ELEMENTS = 32
DEPTH = 2  # batches in flight per worker: one computing, one waiting in its pipe


class Ticket:
    """One step's deferred Jacobian: `jacobians()` -> (A [B, 42, 42], Bu [B, 42, 15])."""

    __slots__ = ("_pipeline", "_id", "_AB", "_asked")

    def __init__(self, pipeline: "JacobianPipeline", job_id: int):
        self._pipeline, self._id, self._AB, self._asked = pipeline, job_id, None, False

    def jacobians(self) -> tuple[np.ndarray, np.ndarray]:
        if self._AB is None:
            self._asked = True
            J = self._pipeline.result(self._id)
            nx = J.shape[1]
            self._AB = (J[:, :, :nx].copy(), J[:, :, nx:].copy())  # as Engine.jacobians
        return self._AB

    def __del__(self):
        if not self._asked:
            self._pipeline.discard(self._id)


class JacobianPipeline:
    """Queues steps' Jacobian jobs over `pool` (a gaitdrake.physics.pool.WorkerPool, or None: this
    process alone, which then computes them in the backward pass, several steps per call) and
    `engine` (this process's gaitdrake.physics.engine.Engine, seeding "implicit")."""

    def __init__(self, pool, engine, batch_elements: int = BATCH_ELEMENTS,
                 local_elements: int = BATCH_ELEMENTS, depth: int = DEPTH):
        self._pool, self._engine = pool, engine
        self._workers = pool.size if pool is not None else 0
        self.batch_elements, self.local_elements, self.depth = batch_elements, local_elements, depth
        self._queued: dict[int, tuple] = {}                  # job id -> inputs, oldest first
        self._sent = [deque() for _ in range(self._workers)]  # per worker: [(id, B)] per batch
        self._done: dict[int, object] = {}                   # job id -> J [B, 42, 57] or error
        self._dropped: set[int] = set()                      # in flight, reply to discard
        self._discards: list[int] = []                       # from Ticket.__del__, reaped later
        self._next_id = 0
        # Elements computed by this process and by the workers (Physics.stats()).
        self.stats = {"local": 0, "workers": 0}

    # ------------------------------------------------------------------ public
    def submit(self, x, u, x_next, force, point, ground_only, t: int) -> Ticket:
        """Queue the Jacobian of a step `Engine.forward` took (arrays are kept, not copied:
        pass arrays nobody else writes to) and keep the workers busy."""
        if self._pool is not None:
            self._pool.check_usable()  # a closed pool (a dead worker, Ctrl-C) takes no more steps
        job_id = self._next_id
        self._next_id += 1
        self._queued[job_id] = (x, u, x_next, force, point, ground_only, t)
        self.service()
        return Ticket(self, job_id)

    def service(self) -> None:
        """Read the replies that have arrived and top every worker up to `depth` batches."""
        self._reap()
        pool = self._pool
        for i in range(self._workers):
            while self._sent[i] and pool.ready(i):
                self._collect(i)
            while len(self._sent[i]) < self.depth and self._queued:
                self._send_batch(i)

    def result(self, job_id: int) -> np.ndarray:
        """J [B, 42, 57] of a job: computed here if still queued (with the queued jobs just
        older than it), else waited for from its worker. Raises the job's DivergenceError."""
        self._reap()
        while job_id not in self._done:
            if job_id in self._queued:
                self._compute_here(job_id)
                continue
            owner = next((i for i, batches in enumerate(self._sent)
                          if any(job_id == j for batch in batches for j, _ in batch)), None)
            if owner is None:
                raise RuntimeError(f"the Jacobian of job {job_id} was already taken or dropped")
            self._collect(owner)
            self.service()
        out = self._done.pop(job_id)
        if isinstance(out, BaseException):
            raise out
        return out

    def drain(self) -> None:
        """Wait for every reply in flight (the pool's pipes are then free for map()); queued
        jobs stay queued."""
        self._reap()
        for i in range(self._workers):
            while self._sent[i]:
                self._collect(i)

    def discard(self, job_id: int) -> None:
        """Forget a job (safe to call from __del__ at any time: only recorded here)."""
        self._discards.append(job_id)

    @property
    def pending(self) -> int:
        """Jobs queued or in flight."""
        return len(self._queued) + sum(len(b) for sent in self._sent for b in sent)

    @property
    def retained(self) -> int:
        """Entries kept beyond the pending jobs: Jacobians computed but not yet taken by their
        tickets, and in-flight jobs whose replies are to be discarded. 0 once every ticket has
        been used or dropped and drain() has run."""
        self._reap()
        return len(self._done) + len(self._dropped)

    # ------------------------------------------------------------------ internals
    def _reap(self) -> None:
        while self._discards:
            job_id = self._discards.pop()
            if self._queued.pop(job_id, None) is None and self._done.pop(job_id, None) is None:
                self._dropped.add(job_id)

    def _batch_args(self, jobs: list[tuple]) -> tuple:
        """Engine.implicit_jacobians arguments of several jobs at once (elements labelled with
        their own step and batch index for error messages)."""
        cat = [np.concatenate([job[k] for job in jobs]) for k in range(6)]
        steps = np.concatenate([np.full(job[0].shape[0], job[6]) for job in jobs])
        elements = np.concatenate([np.arange(job[0].shape[0]) for job in jobs])
        return (*cat, steps, elements)

    def _send_batch(self, i: int) -> None:
        # The oldest queued jobs, up to batch_elements (at least one). Near the end of the queue
        # one job per batch, so that the two ends meet with little left in flight.
        one = len(self._queued) <= 2 * (self._workers + 1)
        ids, n = [], 0
        for job_id, job in self._queued.items():
            if ids and (one or n + job[0].shape[0] > self.batch_elements):
                break
            ids.append(job_id)
            n += job[0].shape[0]
        jobs = [self._queued.pop(j) for j in ids]
        self._pool.send(i, "implicit_jacobians", self._batch_args(jobs))
        self._sent[i].append([(j, job[0].shape[0]) for j, job in zip(ids, jobs)])

    def _collect(self, i: int) -> None:
        """Read worker i's oldest reply (waiting for it) into _done."""
        batch = self._sent[i].popleft()
        try:
            J = self._pool.receive(i)
        except DivergenceError as e:
            J = e
        lo = 0
        for job_id, n in batch:
            if job_id in self._dropped:
                self._dropped.discard(job_id)
            else:
                self._done[job_id] = J if isinstance(J, BaseException) else J[lo:lo + n]
            lo += n
        self.stats["workers"] += lo

    def _compute_here(self, job_id: int) -> None:
        # job_id and the queued jobs just older than it, up to local_elements (at least one):
        # in a backward pass, the next ones it will ask for.
        ids, n = [], 0
        for j in reversed(self._queued):  # newest first
            if j > job_id:
                continue
            m = self._queued[j][0].shape[0]
            if ids and n + m > self.local_elements:
                break
            ids.append(j)
            n += m
        ids.reverse()
        jobs = [self._queued.pop(j) for j in ids]
        self.service()  # the workers should not wait while this process computes
        try:
            J = self._engine.implicit_jacobians(*self._batch_args(jobs))
        except DivergenceError as e:
            J = e
        lo = 0
        for j, job in zip(ids, jobs):
            m = job[0].shape[0]
            self._done[j] = J if isinstance(J, BaseException) else J[lo:lo + m]
            lo += m
        self.stats["local"] += lo

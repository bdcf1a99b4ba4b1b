"""Pipelined step Jacobians (gaitdrake.physics.pipeline): a rollout's values and gradients equal the
in-process eager ones bit for bit, whoever computes each Jacobian; unused jobs are dropped;
failures reach the caller."""
import gc
import os
import signal

import numpy as np
import pytest
import torch

from gaitdrake.body.skeleton import GRAVITY, Subject
from gaitdrake.physics.bridge import Physics, Tuning
from gaitdrake.physics.engine import Engine
from gaitdrake.physics.pipeline import JacobianPipeline
from gaitdrake.physics.pool import WorkerPool


@pytest.fixture(scope="module")
def eager():
    """Every step's Jacobian computed in its forward pass, in this process."""
    with Physics.tuned(Tuning(pipeline=False), workers=0) as ph:
        assert not ph.pipelined
        yield ph


def rollout(ph, T=10, B=5, seed=3):
    """A B x T rollout in contact (joint PD plus noise), with contacts; returns the final
    state, every step's contact forces and the gradients of a loss on states and torques."""
    sk = ph.skeleton
    L = sk.layout
    rng = np.random.default_rng(seed)
    x0 = torch.tensor(np.tile(sk.standing_x(), (B, 1)), requires_grad=True)
    noise = torch.tensor(rng.normal(0.0, 20.0, (T, B, L.nu)), requires_grad=True)
    q_ref = x0.detach()[:, L.joint_q]
    x, loss, forces = x0, 0.0, []
    for t in range(T):
        u = 2000.0 * (q_ref - x[:, L.joint_q]) + noise[t]
        x, force, _ = ph.step_with_contacts(x, u, t=t)
        forces.append(force)
        loss = loss + x[:, L.base_xyz_q[2]].sum() + 1e-3 * x[:, L.nq:].square().sum()
    loss.backward()
    return x.detach(), torch.stack(forces), x0.grad, noise.grad


def assert_same(a, b):
    for p, q in zip(a, b):
        assert torch.equal(p, q)


def test_pipelined_rollout_equals_eager_whoever_computes(eager):
    reference = rollout(eager)
    assert reference[1].abs().sum() > 0  # in contact
    with Physics(workers=0) as alone:  # deferred to the backward pass, several steps a call
        assert alone.pipelined
        assert_same(reference, rollout(alone))
        stats = alone.stats()
        assert stats["computed_here"] == 10 * 5 and stats["computed_by_workers"] == 0
        assert stats["pending"] == 0 and stats["retained"] == 0
    with Physics(workers=2) as ph, Physics.tuned(Tuning(pipeline=False), workers=2) as lockstep:
        assert ph.pipelined and not lockstep.pipelined
        assert_same(reference, rollout(lockstep))
        # Mixed: the workers take the oldest jobs, this process the newest in backward.
        assert_same(reference, rollout(ph))
        stats = ph.stats()
        assert stats["computed_here"] + stats["computed_by_workers"] == 10 * 5
        assert stats["pending"] == 0 and stats["retained"] == 0


def engine_steps(engine, T, B, seed):
    """T double steps of B elements in contact: [(x, u, x_next, force, point, ground_only)]."""
    sk, L = engine.skeleton, engine.layout
    rng = np.random.default_rng(seed)
    x = np.tile(sk.standing_x(), (B, 1))
    q_ref = x[:, L.joint_q].copy()
    steps = []
    for t in range(T):
        u = 2000.0 * (q_ref - x[:, L.joint_q]) + rng.normal(0.0, 20.0, (B, L.nu))
        x_next, force, point, ground_only = engine.forward(x, u, t)
        steps.append((x, u, x_next, force, point, ground_only))
        x = x_next
    return steps


@pytest.mark.parametrize("settings", [
    {},                                               # default: workers oldest, here newest
    {"depth": 0},                                     # nothing sent: all computed here
    {"depth": 100},                                   # all sent: all computed by the worker
    {"batch_elements": 5, "local_elements": 5},       # batches down to one step
])
def test_pipeline_equals_eager_jacobians_whoever_computes(settings):
    """JacobianPipeline with one worker: every step's Jacobian, taken newest first as in a
    backward pass, equals Engine.jacobians of the same step bit for bit."""
    T, B = 10, 5
    engine = Engine()
    steps = engine_steps(engine, T, B, seed=4)
    pool = WorkerPool(1, (Subject(), 0.005, GRAVITY))
    try:
        pipe = JacobianPipeline(pool, engine, **settings)
        tickets = [pipe.submit(*step, t) for t, step in enumerate(steps)]
        if settings.get("depth") == 100:
            pipe.drain()  # the worker has every reply in before the "backward pass"
        for t in reversed(range(T)):
            x, u = steps[t][:2]
            _, A, Bu = engine.jacobians(x, u, t)
            A_p, Bu_p = tickets[t].jacobians()
            assert np.array_equal(A, A_p) and np.array_equal(Bu, Bu_p)
        assert pipe.pending == 0 and pipe.retained == 0
        assert pipe.stats["local"] + pipe.stats["workers"] == T * B
        if settings.get("depth") == 0:
            assert pipe.stats["workers"] == 0
        if settings.get("depth") == 100:
            assert pipe.stats["local"] == 0
    finally:
        pool.close()


def test_pipeline_by_default_up_to_three_processes():
    with Physics(workers=0) as alone, Physics(workers=3) as three, Physics(workers=4) as four:
        assert alone.pipelined and three.pipelined
        assert not four.pipelined  # the caller's double steps would bound the rollout


def test_unused_jobs_are_dropped_and_synchronous_calls_still_work(eager):
    with Physics(workers=2) as ph:
        sk = ph.skeleton
        x = torch.tensor(np.tile(sk.standing_x(), (4, 1)), requires_grad=True)
        u = torch.zeros(4, 15)
        for t in range(20):  # graphs freed at once: nobody will ask for these Jacobians
            ph.step(x, u, t=t)
        gc.collect()
        # A synchronous call first collects the replies in flight, dropped jobs' included.
        for a, b in zip(eager.step_jacobians(x.detach().numpy(), u.numpy()),
                        ph.step_jacobians(x.detach().numpy(), u.numpy())):
            assert np.array_equal(a, b)
        stats = ph.stats()
        assert stats["pending"] == 0 and stats["retained"] == 0
        # Replies of dropped jobs in flight do not upset a synchronous call.
        for t in range(3):
            ph.step(x, u, t=t)
        for a, b in zip(eager.step_jacobians(x.detach().numpy(), u.numpy()),
                        ph.step_jacobians(x.detach().numpy(), u.numpy())):
            assert np.array_equal(a, b)
        # A Jacobian asked for twice (retain_graph) is computed once and reused.
        y = ph.step(x, u)
        y.sum().backward(retain_graph=True)
        g1 = x.grad.clone()
        x.grad = None
        y.sum().backward()
        assert torch.equal(g1, x.grad)


def test_dead_worker_under_a_pipelined_rollout_is_a_clear_error():
    ph = Physics(workers=2)
    pid = ph.worker_pids[0]
    x = torch.tensor(np.tile(ph.skeleton.standing_x(), (3, 1)), requires_grad=True)
    os.kill(pid, signal.SIGKILL)
    os.waitid(os.P_PID, pid, os.WEXITED | os.WNOWAIT)  # dead before we write (not reaped)
    with pytest.raises(RuntimeError, match="died unexpectedly"):
        ph.step(x, torch.zeros(3, 15))
    with pytest.raises(RuntimeError, match="closed"):
        ph.step(x, torch.zeros(3, 15))
    ph.close()

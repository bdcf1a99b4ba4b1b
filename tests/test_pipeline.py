"""Pipelined step Jacobians (gaitdrake.physics.pipeline): a rollout's values and gradients equal the
in-process eager ones bit for bit, whoever computes each Jacobian; unused jobs are dropped;
failures reach the caller."""
import gc
import os
import signal

import numpy as np
import pytest
import torch

from gaitdrake.physics.bridge import Physics


@pytest.fixture(scope="module")
def eager():
    """Every step's Jacobian computed in its forward pass, in this process."""
    with Physics(workers=0, pipeline=False) as ph:
        assert ph._pipeline is None
        yield ph


def rollout(ph, T=10, B=5, seed=3, before_backward=None):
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
    if before_backward is not None:
        before_backward(ph)
    loss.backward()
    return x.detach(), torch.stack(forces), x0.grad, noise.grad


def assert_same(a, b):
    for p, q in zip(a, b):
        assert torch.equal(p, q)


def test_pipelined_rollout_equals_eager_whoever_computes(eager):
    reference = rollout(eager)
    assert reference[1].abs().sum() > 0  # in contact
    with Physics(workers=0) as alone:  # deferred to the backward pass, several steps a call
        assert alone._pipeline is not None
        assert_same(reference, rollout(alone))
        assert alone._pipeline.stats["local"] == 10 * 5 and alone._pipeline.pending == 0
    with Physics(workers=2) as ph, Physics(workers=2, pipeline=False) as lockstep:
        assert ph._pipeline is not None and lockstep._pipeline is None
        assert_same(reference, rollout(lockstep))
        pipe = ph._pipeline
        # Mixed: the workers take the oldest jobs, this process the newest in backward.
        assert_same(reference, rollout(ph))
        assert pipe.pending == 0
        # Every Jacobian computed here: no batch is ever sent.
        pipe.depth, before = 0, dict(pipe.stats)
        assert_same(reference, rollout(ph))
        assert pipe.stats["workers"] == before["workers"] and pipe.stats["local"] > before["local"]
        # Every Jacobian from the workers: let them finish the queue before the backward pass.
        def finish(p):
            while p._pipeline._queued:
                p._pipeline.service()
            p._pipeline.drain()
        pipe.depth, before = 2, dict(pipe.stats)
        assert_same(reference, rollout(ph, before_backward=finish))
        assert pipe.stats["local"] == before["local"]
        assert pipe.stats["workers"] == before["workers"] + 10 * 5
        # Batches of any size, down to one step.
        pipe.batch_elements, pipe.local_elements = 5, 5
        assert_same(reference, rollout(ph))


def test_pipeline_by_default_up_to_three_processes():
    with Physics(workers=0) as alone, Physics(workers=3) as three, Physics(workers=4) as four, \
            Physics(workers=2, seeding="symmetry") as autodiff:
        assert alone._pipeline is not None and three._pipeline is not None
        assert four._pipeline is None  # the caller's double steps would bound the rollout
        assert autodiff._pipeline is None  # its Jacobian comes with its own AutoDiffXd step


def test_unused_jobs_are_dropped_and_synchronous_calls_still_work(eager):
    with Physics(workers=2) as ph:
        sk = ph.skeleton
        x = torch.tensor(np.tile(sk.standing_x(), (4, 1)), requires_grad=True)
        u = torch.zeros(4, 15)
        for t in range(20):  # graphs freed at once: nobody will ask for these Jacobians
            ph.step(x, u, t=t)
        gc.collect()
        pipe = ph._pipeline
        pipe.service()
        pipe.drain()
        assert pipe.pending == 0 and not pipe._done and not pipe._dropped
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
    ph._pool._procs[0].wait(timeout=10)
    with pytest.raises(RuntimeError, match="died unexpectedly"):
        ph.step(x, torch.zeros(3, 15))
    with pytest.raises(RuntimeError, match="closed"):
        ph.step(x, torch.zeros(3, 15))
    ph.close()

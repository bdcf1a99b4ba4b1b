"""The Drake↔torch bridge against independent references: central differences, gradcheck,
analytic free fall, momentum conservation, static equilibrium, the friction cone, worker pools."""
import gc
import inspect
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from gaitdrake.body.skeleton import GRAVITY, MarkerKinematics, center_of_mass
from gaitdrake.errors import DivergenceError
from gaitdrake.physics.bridge import Physics, Tuning, chunk_sizes
from gaitdrake.physics.engine import Engine
from gaitdrake.vae.loss import vgrf_bw

MU = 0.8
# Bounds on waiting for processes to start or stop: they only bound a hang (a busy machine may
# take long), never a measured duration.
HANG_S = 300.0


@pytest.fixture(scope="module")
def physics():
    with Physics(workers=0) as ph:
        yield ph


def perturbed_standing(ph, B, seed, v_sd=0.3, u_sd=20.0):
    """B standing states in contact with random velocities, and random torques (N m)."""
    rng = np.random.default_rng(seed)
    L = ph.skeleton.layout
    x = np.tile(ph.skeleton.standing_x(), (B, 1))
    x[:, L.nq:] += rng.normal(0.0, v_sd, (B, L.nv))
    x[:, L.base_rpy_q[2]] += rng.normal(0.0, 0.5, B)  # a non-trivial heading
    u = rng.normal(0.0, u_sd, (B, L.nu))
    return x, u


def central_difference_jacobian(ph, x, u, h=1e-6):
    """[42, 57] ∂x_next/∂[x, u] of one element by central differences of the double step."""
    z = np.concatenate([x, u])
    nx = x.size
    J = np.empty((nx, z.size))
    for i in range(z.size):
        zp, zm = z.copy(), z.copy()
        zp[i] += h
        zm[i] -= h
        fp = ph.step_array(zp[None, :nx], zp[None, nx:])[0]
        fm = ph.step_array(zm[None, :nx], zm[None, nx:])[0]
        J[:, i] = (fp - fm) / (2 * h)
    return J


def test_jacobians_match_central_differences_in_contact(physics):
    x, u = perturbed_standing(physics, 2, seed=0)
    x_next, A, Bu = physics.step_jacobians(x, u)
    assert A.shape == (2, 42, 42) and Bu.shape == (2, 42, 15)
    assert np.allclose(x_next, physics.step(torch.tensor(x), torch.tensor(u)).numpy(), atol=1e-10)
    for b in range(2):
        J = np.concatenate([A[b], Bu[b]], axis=1)
        J_fd = central_difference_jacobian(physics, x[b], u[b])
        assert np.linalg.norm(J - J_fd) / np.linalg.norm(J_fd) < 1e-5
        # The pelvis x, y, yaw columns on their own (small: the ground is flat and isotropic;
        # not drowned by the big blocks).
        L = physics.skeleton.layout
        for i in (L.q_index("pelvis_x"), L.q_index("pelvis_y"), L.q_index("pelvis_rz")):
            assert np.linalg.norm(J[:, i] - J_fd[:, i]) <= 1e-5 * np.linalg.norm(J_fd[:, i]) + 1e-7


def test_gradcheck_three_step_rollout_in_contact(physics):
    x, u = perturbed_standing(physics, 1, seed=2)
    x0 = torch.tensor(x, requires_grad=True)
    us = torch.tensor(np.stack([u, 0.5 * u, -u], axis=0), requires_grad=True)  # [3, 1, 15]

    def rollout(x0, us):
        xt = x0
        for t in range(us.shape[0]):
            xt = physics.step(xt, us[t], t=t)
        return xt

    assert torch.autograd.gradcheck(rollout, (x0, us), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_free_fall_matches_semi_implicit_euler():
    with Physics(workers=0) as ph:
        L = ph.skeleton.layout
        x = ph.skeleton.standing_x()
        x[L.base_xyz_q[2]] += 1.0  # 1 m above the ground: no contact for the 20 steps
        z0, dt = x[L.base_xyz_q[2]], ph.dt
        xs = torch.tensor(x[None])
        for k in range(1, 21):
            xs, f, p = ph.step_with_contacts(xs, torch.zeros(1, 15), t=k - 1)
            # SAP's update v_k = v_{k-1} − g dt, z_k = z_{k-1} + dt v_k, solved exactly:
            z_exact = z0 - GRAVITY * dt**2 * k * (k + 1) / 2
            assert xs[0, L.base_xyz_q[2]].item() == pytest.approx(z_exact, abs=1e-10)
            assert torch.all(f == 0) and torch.all(torch.isnan(p))
        v = xs[0, L.nq:].numpy()
        assert v[L.base_v_v[2]] == pytest.approx(-GRAVITY * dt * 20, abs=1e-10)
        assert np.allclose(xs[0, L.joint_q].numpy(), x[L.joint_q], atol=1e-12)


def test_flight_without_gravity_conserves_momentum():
    """Linear and angular momentum (about the world origin) in zero-gravity flight, zero torques.

    Internal forces (joint damping, joint limits) cancel in the momentum balance; what remains is
    the first-order drift of semi-implicit Euler (the step uses M(q_k) for the whole interval).
    So the drift must be small and halve when dt halves; an external force would not vanish
    with dt (gravity would change P by m g T = 147 N s, ~3 |P0| here)."""
    drift = {}
    for dt in (0.005, 0.0025):
        with Physics.tuned(Tuning(gravity_m_s2=0.0), dt=dt, workers=0) as ph:
            L = ph.skeleton.layout
            x = ph.skeleton.standing_x()
            x[L.base_xyz_q[2]] += 1.0
            x[L.nq:] = np.random.default_rng(3).normal(0.0, 1.0, L.nv)
            plant = ph.skeleton.plant  # momentum does not depend on gravity
            ctx = plant.CreateDefaultContext()

            def momentum(x):
                plant.SetPositionsAndVelocities(ctx, x)
                h = plant.CalcSpatialMomentumInWorldAboutPoint(ctx, np.zeros(3))
                return h.translational().copy(), h.rotational().copy()

            P0, H0 = momentum(x)
            xs = torch.tensor(x[None])
            for t in range(int(round(0.2 / dt))):
                xs, f, _ = ph.step_with_contacts(xs, torch.zeros(1, 15), t=t)
                assert torch.all(f == 0)  # in flight throughout
            P, H = momentum(xs[0].numpy())
            drift[dt] = (np.linalg.norm(P - P0) / np.linalg.norm(P0),
                         np.linalg.norm(H - H0) / np.linalg.norm(H0))
            assert np.linalg.norm(xs[0, L.nq:].numpy() - x[L.nq:]) > 0.1  # the joints did move
            # The ground still pushes back on the zero-gravity plant (own geometry ids).
            _, f, _ = ph.step_with_contacts(torch.tensor(ph.skeleton.standing_x()[None]),
                                            torch.zeros(1, 15))
            assert f[0, :, 2].sum() > 0
    for i in range(2):
        assert drift[0.005][i] < 0.02
        # first-order integration error: halving dt halves the drift
        assert drift[0.005][i] / drift[0.0025][i] == pytest.approx(2.0, abs=0.2)


def test_standing_contact_forces_carry_body_weight(physics):
    sk = physics.skeleton
    L = sk.layout
    x = torch.tensor(sk.standing_x()[None])
    q_ref = x[0, L.joint_q].clone()
    fz = []
    for t in range(200):
        u = (3000.0 * (q_ref - x[0, L.joint_q]))[None]
        x, f, _ = physics.step_with_contacts(x, u, t=t)
        fz.append(f[0, :, 2].sum().item())
    assert np.mean(fz[-50:]) == pytest.approx(sk.weight_n, rel=0.01)
    left, right = f[0, :4, 2].sum().item(), f[0, 4:, 2].sum().item()
    assert left == pytest.approx(right, rel=1e-6)  # the pose is symmetric


def test_contact_forces_lie_in_friction_cone(physics):
    sk = physics.skeleton
    L = sk.layout
    x0 = sk.standing_x()
    x0[L.nq:][L.base_v_v[0]] = 1.5  # the pelvis pushed forward: the feet must slide
    rng = np.random.default_rng(4)
    u = rng.normal(0.0, 30.0, (2, 40, 15))
    (r0, r1) = physics.simulate(np.stack([x0, sk.standing_x()]), u)
    ratios = []
    for r in (r0, r1):
        f = r.contact_force
        n, ft = f[..., 2], np.linalg.norm(f[..., :2], axis=-1)
        touching = ~np.isnan(r.contact_point[..., 0])
        assert np.all(n[touching] >= 0) and np.all(f[~touching] == 0)
        assert np.all(ft[touching] <= MU * n[touching] * (1 + 1e-6) + 1e-9)
        ratios.append(ft[touching] / np.maximum(n[touching], 1e-12))
    assert np.max(ratios[0]) > 0.79  # sliding happened, so the cone bound was exercised


def test_public_constructor_takes_subject_dt_workers_only():
    assert list(inspect.signature(Physics).parameters) == ["subject", "dt", "workers"]
    with pytest.raises(ValueError, match="spin_ms must be >= 0"):
        Tuning(spin_ms=-1.0)
    with pytest.raises(ValueError, match="allocator must be one of"):
        Tuning(allocator="jemalloc")
    with pytest.raises(ValueError, match="workers must be None or >= 0"):
        Physics(workers=-1)


def test_worker_side_modules_do_not_import_torch():
    """Worker processes import gaitdrake.physics.pool and the engine, not torch (the package
    exports Physics on first use)."""
    code = ("import sys, gaitdrake.physics.pool, gaitdrake.physics.engine; "
            "print(any(m == 'torch' or m.startswith('torch.') for m in sys.modules)); "
            "from gaitdrake.physics import Physics; print(Physics.__module__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=HANG_S, check=True)
    assert out.stdout.split() == ["False", "gaitdrake.physics.bridge"]


def test_one_and_three_processes_identical_and_no_orphans(physics):
    """This process and two workers share each batch, in chunks that follow the measured
    speeds: results equal the in-process ones bit for bit, also across allocators (this
    process runs glibc's malloc, the workers mimalloc)."""
    x, u = perturbed_standing(physics, 5, seed=5)
    us = np.random.default_rng(6).normal(0, 10, (5, 4, 15))
    with Physics(workers=3) as two:
        pids = two.worker_pids
        assert len(pids) == 2 and two.workers == 3
        assert two.allocator == "mimalloc"  # cmeel-mimalloc is a dependency on Linux
        for pid in pids:
            assert "libmimalloc" in Path(f"/proc/{pid}/maps").read_text()
        for _ in range(3):  # the split follows the measured speeds, which change from call to call
            for a, b in zip(physics.step_jacobians(x, u), two.step_jacobians(x, u)):
                assert np.array_equal(a, b)
        assert np.array_equal(physics.step(torch.tensor(x), torch.tensor(u)).numpy(),
                              two.step(torch.tensor(x), torch.tensor(u)).numpy())
        for r1, r2 in zip(physics.simulate(x, us), two.simulate(x, us)):
            for k in ("x", "contact_force", "contact_point", "markers"):
                assert np.array_equal(getattr(r1, k), getattr(r2, k), equal_nan=True)
        grads = []
        for ph in (physics, two):
            x0 = torch.tensor(x, requires_grad=True)
            ut = torch.tensor(u, requires_grad=True)
            ph.step(ph.step(x0, ut), ut, t=1).square().sum().backward()
            grads.append((x0.grad, ut.grad))
        assert torch.equal(grads[0][0], grads[1][0]) and torch.equal(grads[0][1], grads[1][1])
        L = physics.skeleton.layout
        # Three processes split 5 elements with at least one each: element 0 is always in this
        # process's chunk, element 3 always in a worker's.
        for b in (0, 3):
            with pytest.raises(DivergenceError, match=f"batch element {b}"):
                bad = x.copy()
                bad[b, L.nq + L.v_index("knee_flexion_r")] = np.nan
                two.step(torch.tensor(bad), torch.tensor(u), t=2)
            two.step(torch.tensor(x), torch.tensor(u))  # still usable after a divergence
    assert wait_gone(pids)


def test_chunks_follow_speed_and_results_do_not_depend_on_them(physics):
    """chunk_sizes: at least one element each, summing to B, more for the faster; and an
    engine's results for a batch equal those of any contiguous chunks of it, bit for bit."""
    assert list(chunk_sizes(5, np.ones(3))) == [2, 2, 1]
    assert list(chunk_sizes(5, np.array([1.0, 3.0, 0.5]))) == [1, 1, 3]
    assert list(chunk_sizes(5, np.array([5.0, 1.0, 1.0]))) == [1, 2, 2]
    assert list(chunk_sizes(2, np.ones(3))) == [1, 1]
    for B in range(1, 9):
        sizes = chunk_sizes(B, np.random.default_rng(B).uniform(0.1, 10.0, 4))
        assert sizes.sum() == B and sizes.min() >= 1 and len(sizes) == min(4, B)
    x, u = perturbed_standing(physics, 5, seed=5)
    engine = Engine()
    whole = engine.jacobians(x, u, 0, True)
    for sizes in ([1, 1, 3], [1, 2, 2], [4, 1]):
        bounds = np.concatenate([[0], np.cumsum(sizes)])
        parts = [engine.jacobians(x[lo:hi], u[lo:hi], 0, True, int(lo))
                 for lo, hi in zip(bounds[:-1], bounds[1:])]
        for k, a in enumerate(whole):
            assert np.array_equal(a, np.concatenate([p[k] for p in parts]), equal_nan=True)


def test_idle_workers_stop_polling(physics):
    """Workers poll for their next message for spin_ms, then block: an idle pool burns no CPU,
    and polling or not, the results are the same."""
    x, u = perturbed_standing(physics, 3, seed=3)
    with Physics.tuned(Tuning(spin_ms=20.0), workers=2) as ph, \
            Physics.tuned(Tuning(spin_ms=0.0), workers=2) as blocking:
        for a, b in zip(ph.step_jacobians(x, u), blocking.step_jacobians(x, u)):
            assert np.array_equal(a, b)
        stat = Path(f"/proc/{ph.worker_pids[0]}/stat")
        tick = os.sysconf("SC_CLK_TCK")

        def cpu_s():
            fields = stat.read_text().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / tick  # utime + stime

        before = cpu_s()
        time.sleep(1.0)
        # At most 20 ms of polling, then asleep; a worker that kept polling would use a good
        # part of the second (clock ticks of 10 ms), however busy the machine.
        assert cpu_s() - before < 0.2


def test_glibc_workers_equal_mimalloc_workers(physics):
    x, u = perturbed_standing(physics, 4, seed=11)
    with Physics.tuned(Tuning(allocator="glibc"), workers=2) as plain, Physics(workers=2) as mim:
        assert plain.allocator == "glibc"
        for pid in plain.worker_pids:
            assert "libmimalloc" not in Path(f"/proc/{pid}/maps").read_text()
        for a, b in zip(plain.step_jacobians(x, u), mim.step_jacobians(x, u)):
            assert np.array_equal(a, b)


def test_divergence_names_step_and_element(physics):
    sk = physics.skeleton
    L = sk.layout
    x = np.tile(sk.standing_x(), (3, 1))
    u = np.zeros((3, 15))
    nan_u = u.copy()
    nan_u[2, 4] = np.inf
    with pytest.raises(DivergenceError, match=r"step 7, batch element 2: non-finite torque"):
        physics.step(torch.tensor(x), torch.tensor(nan_u), t=7)
    deep = x.copy()
    deep[1, L.base_xyz_q[2]] -= 0.10  # 10 cm into the ground
    with pytest.raises(DivergenceError, match=r"step 3, batch element 1: .*(penetrates|speed)"):
        physics.step(torch.tensor(deep), torch.tensor(u), t=3)
    fast = x.copy()
    fast[0, L.nq:][L.joint_v[6]] = 80.0  # knee at 80 rad/s
    with pytest.raises(DivergenceError, match=r"step 0, batch element 0: state joint rate knee_flexion_l_w = 80.0"):
        physics.step_jacobians(fast, u)
    with pytest.raises(ValueError, match=r"x must have shape"):
        physics.step(torch.zeros(2, 41), torch.zeros(2, 15))


def test_markers_equal_marker_kinematics_and_gradcheck(physics):
    sk = physics.skeleton
    rng = np.random.default_rng(7)
    q = np.tile(sk.standing_q(), (3, 1)) + rng.normal(0, 0.2, (3, 21))
    p = physics.markers(torch.tensor(q)).numpy()
    mk = MarkerKinematics(sk)
    for b in range(3):
        assert np.allclose(p[b], mk.positions(q[b]), atol=1e-14)
    assert p.shape == (3, 20, 3)
    qt = torch.tensor(q[:2], requires_grad=True)
    assert torch.autograd.gradcheck(physics.markers, (qt,), eps=1e-6, atol=1e-7)


def test_centre_of_mass_equals_drake_and_gradcheck(physics):
    sk = physics.skeleton
    rng = np.random.default_rng(8)
    q = np.tile(sk.standing_q(), (3, 1)) + rng.normal(0, 0.2, (3, 21))
    p, com = physics.markers_and_com(torch.tensor(q))
    assert p.shape == (3, 20, 3) and com.shape == (3, 3)
    assert np.allclose(p.numpy(), physics.markers(torch.tensor(q)).numpy(), atol=1e-14)
    assert np.allclose(com.numpy(), center_of_mass(sk, q), atol=1e-14)
    qt = torch.tensor(q[:2], requires_grad=True)
    assert torch.autograd.gradcheck(lambda a: physics.markers_and_com(a)[1], (qt,), eps=1e-6, atol=1e-7)


def test_vertical_grf_from_the_centre_of_mass_equals_contact_forces(physics):
    """A 3 cm drop onto both feet with damped joints: the landing's peak is several body
    weights; the loss's COM estimate must follow the simulator's summed normal forces."""
    sk = physics.skeleton
    L = sk.layout
    x0 = sk.standing_x()
    x0[L.base_xyz_q[2]] += 0.03
    T = 60
    ro = physics.simulate(x0[None], np.zeros((1, T, L.nu)))[0]
    _, com = physics.markers_and_com(torch.from_numpy(ro.x[:, :L.nq]))
    est = vgrf_bw(com[None], physics.dt)[0].numpy()          # steps 1..T-1
    fz = np.nansum(ro.contact_force[..., 2], axis=1) / sk.weight_n
    assert fz.max() > 2.0                                    # an impact, not quiet stance
    assert np.abs(est - fz[1:]).max() < 0.005 * fz.max()


def wait_gone(pids, timeout=HANG_S):
    """True once none of pids exists (reaped or never a child of ours)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        alive = []
        for pid in pids:
            try:
                os.kill(pid, 0)
                alive.append(pid)
            except ProcessLookupError:
                pass
        if not alive:
            return True
        time.sleep(0.05)
    return False


def test_workers_stop_on_garbage_collection_and_on_a_dead_worker():
    ph = Physics(workers=2)
    pids = ph.worker_pids
    child = os.fork()
    if child == 0:  # a forked copy (think DataLoader worker): refuses work, dropping it is harmless
        try:
            ph.step_jacobians(np.tile(ph.skeleton.standing_x(), (2, 1)), np.zeros((2, 15)))
            code = 1
        except RuntimeError:
            code = 0
        del ph
        gc.collect()
        os._exit(code)
    assert os.waitpid(child, 0)[1] == 0
    x = np.tile(ph.skeleton.standing_x(), (2, 1))
    assert ph.step_jacobians(x, np.zeros((2, 15)))[0].shape == (2, 42)
    del ph
    gc.collect()
    assert wait_gone(pids)
    ph = Physics(workers=3)  # this process and two workers
    pids = ph.worker_pids
    x = np.tile(ph.skeleton.standing_x(), (3, 1))
    os.kill(pids[0], signal.SIGKILL)
    wait_dead(pids[0])  # dead before we write: the send fails
    with pytest.raises(RuntimeError, match="died unexpectedly"):
        ph.step_jacobians(x, np.zeros((3, 15)))
    assert wait_gone(pids)  # the surviving worker was shut down too
    with pytest.raises(RuntimeError, match="closed"):
        ph.step_jacobians(x, np.zeros((3, 15)))
    ph.close()
    ph.close()  # idempotent


def wait_dead(pid):
    """Block until child process pid has exited, leaving it for its owner to reap."""
    os.waitid(os.P_PID, pid, os.WEXITED | os.WNOWAIT)


def test_ctrl_c_leaves_no_worker_behind(tmp_path):
    script = tmp_path / "run.py"
    script.write_text(textwrap.dedent("""
        import sys, numpy as np, torch
        from gaitdrake.physics.bridge import Physics
        ph = Physics(workers=3)
        print(*ph.worker_pids, flush=True)
        x = torch.tensor(np.tile(ph.skeleton.standing_x(), (4, 1)), requires_grad=True)
        ph.step(x, torch.zeros(4, 15))
        print("stepping", flush=True)
        while True:
            ph.step(x, torch.zeros(4, 15))
    """))
    root = Path(__file__).resolve().parent.parent
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True,
                            cwd=root, start_new_session=True)
    try:
        pids = [int(p) for p in proc.stdout.readline().split()]
        assert len(pids) == 2
        assert proc.stdout.readline().strip() == "stepping"  # inside the stepping loop
        os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the whole group
        assert proc.wait(timeout=HANG_S) != 0
        assert wait_gone(pids)
    finally:
        if proc.poll() is None:
            proc.kill()


def test_gradient_and_double_paths_agree_and_float32_is_cast(physics):
    x, u = perturbed_standing(physics, 2, seed=8)
    xt = torch.tensor(x, dtype=torch.float32).double().requires_grad_()
    with_grad = physics.step_with_contacts(xt, torch.tensor(u))
    with torch.no_grad():
        without = physics.step_with_contacts(xt, torch.tensor(u))
    assert with_grad[0].requires_grad and not without[0].requires_grad
    assert torch.allclose(with_grad[0], without[0], atol=1e-10, rtol=0)
    assert torch.equal(with_grad[1], without[1])
    assert torch.equal(torch.isnan(with_grad[2]), torch.isnan(without[2]))
    x32 = torch.tensor(x, dtype=torch.float32, requires_grad=True)
    y = physics.step(x32, torch.tensor(u, dtype=torch.float32))
    assert y.dtype == torch.float64
    y.sum().backward()
    assert x32.grad.dtype == torch.float32 and torch.isfinite(x32.grad).all()


def test_interpreter_exit_without_close_leaves_no_worker_behind(tmp_path):
    script = tmp_path / "leave.py"
    script.write_text(textwrap.dedent("""
        from gaitdrake.physics.bridge import Physics
        ph = Physics(workers=3)
        print(*ph.worker_pids, flush=True)
        KEEP = [ph]  # still referenced at exit: the atexit hook (or EOF on their pipes) stops them
    """))
    root = Path(__file__).resolve().parent.parent
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, cwd=root,
                         timeout=HANG_S)
    assert out.returncode == 0, out.stderr
    pids = [int(p) for p in out.stdout.split()]
    assert len(pids) == 2 and wait_gone(pids)


def test_foot_on_foot_contact_is_not_a_ground_reaction(physics):
    sk = physics.skeleton
    L = sk.layout
    x = sk.standing_x()
    x[L.base_xyz_q[2]] += 0.3  # off the ground
    x[L.q_index("hip_adduction_l")] = x[L.q_index("hip_adduction_r")] = 0.06  # feet overlap
    context = sk.diagram.CreateDefaultContext()
    context.SetDiscreteState(x)
    sk.diagram.get_input_port(0).FixValue(context, np.zeros(15))
    results = sk.plant.get_contact_results_output_port().Eval(sk.plant.GetMyContextFromRoot(context))
    assert results.num_point_pair_contacts() >= 1  # Drake sees the feet touching
    _, f, p = physics.step_with_contacts(torch.tensor(x[None]), torch.zeros(1, 15))
    assert torch.all(f == 0) and torch.all(torch.isnan(p))

"""The implicit-function Jacobian of a SAP step (gaitdrake.physics.sap_ift, gaitdrake.physics.tree_derivatives)
against Drake's AutoDiffXd: its rigid-body pieces one by one, and the whole Jacobian in contact,
near joint limits, in flight, at 5 and 20 ms, and where it must fall back."""
import numpy as np
import pytest
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.multibody.tree import JacobianWrtVariable

from gaitdrake.body.skeleton import BASE_JOINT, Subject
from gaitdrake.physics.engine import Engine
from gaitdrake.physics.sap_ift import project_cones
from gaitdrake.physics.tree_derivatives import TreeDerivatives, rpy_maps

S = Subject()


def states(sk, B, seed, q_sd=0.0):
    """B standing states with random velocities (and joint angles), and torques (N m)."""
    rng = np.random.default_rng(seed)
    L = sk.layout
    x = np.tile(sk.standing_x(), (B, 1))
    x[:, L.nq:] += rng.normal(0.0, 0.3, (B, L.nv))
    x[:, L.base_rpy_q] += rng.normal(0.0, 0.3, (B, 3))
    x[:, L.joint_q] += rng.normal(0.0, q_sd, (B, len(L.joint_q)))
    return x, rng.normal(0.0, 20.0, (B, L.nu))


@pytest.fixture(scope="module")
def engines():
    return {(s, dt): Engine(S, dt, seeding=s)
            for s in ("implicit", "full") for dt in (0.005, 0.02)}


def autodiff(engine, q, v=None):
    """Drake's AutoDiffXd plant context at q (seeded, 21 directions) and v (unseeded)."""
    v = np.zeros_like(q) if v is None else v
    ctx = engine.plant_ad.CreateDefaultContext()
    engine.plant_ad.SetPositionsAndVelocities(ctx, np.concatenate([
        InitializeAutoDiff(q[:, None])[:, 0], InitializeAutoDiff(v[:, None], np.zeros((v.size, 0)))[:, 0]]))
    return ctx


def test_tree_derivatives_equal_autodiff(engines):
    e = engines[("full", 0.005)]
    plant, ctx, pad = e.plant, e.kin_context, e.plant_ad
    tree = TreeDerivatives(plant, BASE_JOINT)
    x, _ = states(e.skeleton, 3, seed=0, q_sd=0.3)
    nq = e.layout.nq
    poses, E = [], []
    for b in range(3):
        plant.SetPositionsAndVelocities(ctx, x[b])
        poses.append(tree.poses(ctx))
        E.append(plant.MakeQDotToVelocityMap(ctx).toarray()[:3, :3])
    tree.update(np.array(poses), np.array(E))
    dMd = tree.mass_diagonal_derivative()
    for b in range(3):
        cad = autodiff(e, x[b, :nq])
        M = pad.CalcMassMatrix(cad)
        assert np.allclose(dMd[b], ExtractGradient(np.diag(M)), rtol=0, atol=1e-12 * np.abs(dMd[b]).max())
        # Contact-like points: on the foot bodies, moving with a weight 0.01 on z (as Drake's
        # contact point between a soft sphere and a stiff ground does).
        scale = np.array([1.0, 1.0, 0.01])
        for s in e.foot_spheres:
            i = tree.index[s.body_index]
            body = pad.get_body(s.body_index)
            X = pad.EvalBodyPoseInWorld(cad, body)
            p_S = X.multiply(InitializeAutoDiff(s.p_BS[:, None], np.zeros((3, 0)))[:, 0])
            p_C = np.array([p_S[0], p_S[1], 0.01 * (p_S[2] - s.radius)])
            J_ad = pad.CalcJacobianTranslationalVelocity(
                cad, JacobianWrtVariable.kV, body.body_frame(), X.inverse().multiply(p_C),
                pad.world_frame(), pad.world_frame())
            pS = ExtractValue(p_S)[:, 0]
            ch = tree.chain(i)  # the coordinates that move the foot: all others give zeros
            dpS_ad, J_val = ExtractGradient(p_S), ExtractValue(J_ad)
            dJ_ad = ExtractGradient(J_ad.reshape(-1)).reshape(3, 21, 21)
            off = np.setdiff1d(np.arange(21), ch)
            assert len(ch) == 12 and not dpS_ad[:, off].any() and not J_val[:, off].any()
            assert not dJ_ad[:, off].any() and not dJ_ad[:, :, off].any()
            dp = tree.point_motion(np.array([b]), np.array([i]), pS[None])
            assert np.allclose(dp[0], dpS_ad[:, ch], atol=1e-13)
            pC = pS * scale - [0, 0, 0.01 * s.radius]
            J, dJ = tree.contact_jacobians(np.array([b]), np.array([i]), pC[None], dp * scale[None, :, None])
            assert np.allclose(J[0], J_val[:, ch], atol=1e-13)
            dense = dJ.dense()
            assert np.allclose(dense[0], dJ_ad[:, ch][:, :, ch], atol=1e-12)
            # The three contractions the implicit Jacobian uses, against the dense tensor.
            rng = np.random.default_rng(i)
            w, Y, g = rng.normal(size=(1, 12)), rng.normal(size=(1, 3, 12)), rng.normal(size=(1, 3))
            assert np.allclose(dJ.times(w), np.einsum("ciak,ca->cik", dense, w), atol=1e-12)
            assert np.allclose(dJ.weighted(Y), np.einsum("cia,ciak->ck", Y, dense), atol=1e-12)
            assert np.allclose(dJ.transposed(g), np.einsum("ciak,ci->cak", dense, g), atol=1e-12)


def test_rpy_maps_equal_drake(engines):
    e = engines[("full", 0.005)]
    x, _ = states(e.skeleton, 4, seed=1)
    L = e.layout
    for b in range(4):
        q, v = x[b, :L.nq], x[b, L.nq:]
        e.plant.SetPositionsAndVelocities(e.kin_context, x[b])
        E, N, dNw = rpy_maps(q[L.base_rpy_q], v[L.base_w_v])
        assert np.allclose(N, e.plant.MakeVelocityToQDotMap(e.kin_context).toarray()[:3, :3], atol=1e-14)
        assert np.allclose(E, e.plant.MakeQDotToVelocityMap(e.kin_context).toarray()[:3, :3], atol=1e-14)
        cad = autodiff(e, q)
        qdot = e.plant_ad.MapVelocityToQDot(cad, InitializeAutoDiff(v[:, None], np.zeros((L.nv, 0)))[:, 0])
        assert np.allclose(dNw, ExtractGradient(qdot)[:3, :3], atol=1e-13)


def full_jacobian(engines, x, u, dt):
    _, A, Bu = engines[("full", dt)].jacobians(x, u)
    return np.concatenate([A, Bu], axis=2)


@pytest.mark.parametrize("dt", [0.005, 0.02])
def test_implicit_jacobian_equals_full_autodiff(engines, dt):
    """In contact (all eight spheres, stiction and sliding), near joint limits, in flight."""
    e = engines[("implicit", dt)]
    sk, L = e.skeleton, e.layout
    x, u = states(sk, 12, seed=2)
    # 4..7: the lumbar joints (which do not move the feet) at or just inside their limits,
    # feet on the ground; 8..11: in flight with hip, knee and ankle at their limits.
    for b, j in zip(range(4, 12), (0, 1, 2, 0, 6, 12, 7, 3)):
        at_lower = b % 2 == 1
        x[b, L.joint_q[j]] = sk.joint_lower[j] + 0.001 * (b % 3) if at_lower else sk.joint_upper[j] - 0.001 * (b % 3)
        if b >= 8:
            x[b, L.base_xyz_q[2]] += 0.3
    before = dict(e.implicit.stats)
    _, A, Bu = e.jacobians(x, u)
    assert e.implicit.stats["implicit"] - before["implicit"] == 12  # no element fell back
    assert e.implicit.stats["limit_impulses"] > before["limit_impulses"]  # limits were met
    J, J_full = np.concatenate([A, Bu], axis=2), full_jacobian(engines, x, u, dt)
    for b in range(12):
        assert np.linalg.norm(J[b] - J_full[b]) <= 1e-9 * np.linalg.norm(J_full[b])


def test_joint_driven_into_its_limit(engines):
    """A knee driven into its lower limit: Drake's limit constraint pushes back, and the
    implicit Jacobian with it equals AutoDiffXd's."""
    e = engines[("implicit", 0.005)]
    sk, L = e.skeleton, e.layout
    x, u = states(sk, 1, seed=3)
    x[0, L.base_xyz_q[2]] += 0.3
    j = 6  # knee_flexion_l
    x[0, L.joint_q[j]] = sk.joint_lower[j] + 1e-4
    x[0, L.nq + L.joint_v[j]] = -5.0
    u[0, j] = -200.0
    before = dict(e.implicit.stats)
    x_next, A, Bu = e.jacobians(x, u)
    assert e.implicit.stats["limit_impulses"] > before["limit_impulses"]
    assert e.implicit.stats["fallback"] == before["fallback"]
    assert x_next[0, L.joint_q[j]] > sk.joint_lower[j] - 0.005 * 5.0  # held, not run through
    J, J_full = np.concatenate([A, Bu], axis=2), full_jacobian(engines, x, u, 0.005)
    assert np.linalg.norm(J[0] - J_full[0]) <= 1e-9 * np.linalg.norm(J_full[0])
    # The safety net: with the limit left out of our model the momentum residual at Drake's v
    # no longer vanishes, and the element goes to AutoDiffXd instead of a wrong Jacobian.
    ij, saved = e.implicit, e.implicit.limit_arrays
    ij.limit_arrays = tuple(a[:0] for a in saved)
    try:
        _, A2, Bu2 = e.jacobians(x, u)
    finally:
        ij.limit_arrays = saved
    assert ij.stats["fallback"] == before["fallback"] + 1
    assert np.array_equal(np.concatenate([A2, Bu2], axis=2), J_full)


def test_foot_on_foot_contact_falls_back_to_autodiff(engines):
    e = engines[("implicit", 0.005)]
    sk, L = e.skeleton, e.layout
    x = sk.standing_x()[None].copy()
    x[0, L.base_xyz_q[2]] += 0.3  # off the ground
    x[0, L.q_index("hip_adduction_l")] = x[0, L.q_index("hip_adduction_r")] = 0.06  # feet overlap
    u = np.zeros((1, L.nu))
    before = e.implicit.stats["fallback"]
    _, A, Bu = e.jacobians(x, u)
    assert e.implicit.stats["fallback"] == before + 1
    J = np.concatenate([A, Bu], axis=2)
    J_full = full_jacobian(engines, x, u, 0.005)
    assert np.linalg.norm(J[0] - J_full[0]) <= 1e-12 * np.linalg.norm(J_full[0])


def test_cone_projection_derivatives_equal_central_differences():
    """project_cones in each region (stiction, sliding, separation): γ against the closed form
    of the R-norm projection, ∂γ/∂y and ∂γ/∂μ̂ against central differences."""
    mu = np.full(3, 0.8)
    Rt, Rn = np.full(3, 2e-4), np.full(3, 2e-2)
    y = np.array([[10.0, -5.0, 40.0],      # stiction: ‖y_t‖ < μ y_n
                  [150.0, 80.0, -1.3],     # sliding
                  [1.0, 1.0, -10.0]])      # separation
    g, dP, dmh = project_cones(y, mu, Rt, Rn)
    assert np.allclose(g[0], y[0]) and np.allclose(g[2], 0.0)
    t = y[1, :2] / np.linalg.norm(y[1, :2])
    assert np.allclose(g[1, :2], 0.8 * g[1, 2] * t) and g[1, 2] > 0  # on the cone, in y_t's direction
    h = 1e-6
    for i in range(3):
        dy = np.zeros((3, 3))
        dy[:, i] = h
        fd = (project_cones(y + dy, mu, Rt, Rn)[0] - project_cones(y - dy, mu, Rt, Rn)[0]) / (2 * h)
        assert np.allclose(dP[:, :, i], fd, rtol=1e-6, atol=1e-8)
    # μ̂ = μ Rt / Rn through Rt with y held fixed
    e = 1e-6 * Rt
    fd = (project_cones(y, mu, Rt + e, Rn)[0] - project_cones(y, mu, Rt - e, Rn)[0]) / (2 * e[:, None])
    assert np.allclose(dmh * (mu / Rn)[:, None], fd, rtol=1e-6, atol=1e-6)

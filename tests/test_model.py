"""gaitdrake.vae.model and gaitdrake.vae.loss: shapes and masks, a valid initializer for any z, bounded
torques, the lowest-foot-point gradient against finite differences, the likelihood and KL
against scipy / torch.distributions."""
import math

import numpy as np
import pytest
import torch
from scipy.stats import norm

from gaitdrake.body.skeleton import GRAVITY, MARKERS, MarkerKinematics
from gaitdrake.io.records import Trial
from gaitdrake.physics.bridge import Physics
from gaitdrake.vae import config as C
from gaitdrake.vae.config import LossConfig, ModelConfig
from gaitdrake.vae.loss import LearnedNoise, elbo_loss, gaussian_nll, kl_normal, regularisers, rmse_cm
from gaitdrake.vae.model import Decoded, GaitClock, GaitVAE, LowestFootPoint

TINY = dict(z_dim=4, d_model=16, n_heads=2, n_layers=1, d_ff=32, hidden=16, depth=1)


def make_trials(skeleton, n_subjects=4, seconds=0.6, rate=100.0, seed=0) -> list[Trial]:
    """Walking-like marker trajectories by forward kinematics of the skeleton: sinusoidal hip
    and knee angles, the pelvis progressing at 1.0-1.3 m/s; one trial per subject."""
    fk, L = MarkerKinematics(skeleton), skeleton.layout
    rng = np.random.default_rng(seed)
    out = []
    for s in range(n_subjects):
        f, amp, v = 0.9 + 0.1 * rng.random(), 0.3 + 0.1 * rng.random(), 1.0 + 0.3 * rng.random()
        t = np.arange(int(seconds * rate)) / rate
        frames = []
        for tk in t:
            q = skeleton.standing_q()
            ph = 2 * np.pi * f * tk
            q[L.q_index("hip_flexion_l")], q[L.q_index("hip_flexion_r")] = amp * np.sin(ph), -amp * np.sin(ph)
            q[L.q_index("knee_flexion_l")] = 0.3 * (1 + np.sin(ph + 1))
            q[L.q_index("knee_flexion_r")] = 0.3 * (1 - np.sin(ph + 1))
            q[L.base_xyz_q[0]] += v * tk
            frames.append(fk.positions(q))
        p = np.array(frames)
        out.append(Trial(marker_names=MARKERS, p_WM=p, mask=np.ones(p.shape[:2], bool), rate_hz=rate,
                         height_m=1.75, mass_kg=75.0, subject=f"s{s}", source=f"synthetic s{s}"))
    return out


EPS32 = float(torch.finfo(torch.float32).eps)


def assert_close_f32(actual, expected, c: float = 8.0, msg: str = "") -> None:
    """Equal up to float32 rounding in another order of operations:
    ‖actual − expected‖ ≤ c · eps32 · √n · ‖expected‖ over the n entries.

    Reordering a float32 sum changes an entry by a few eps times the size of its summands.
    Bounding every entry's error by c · eps32 · ‖expected‖ (no entry exceeds the norm) and
    summing n such errors in quadrature gives the bound; c = 8 leaves a margin over the
    ~1 eps · max|entry| observed. A genuinely different result (another batch, a lost or
    doubled term) differs by a fraction of ‖expected‖, orders of magnitude above it."""
    a = torch.as_tensor(actual).detach().to(torch.float64)
    e = torch.as_tensor(expected).detach().to(torch.float64)
    bound = c * EPS32 * math.sqrt(max(e.numel(), 1)) * float(e.norm())
    err = float((a - e).norm())
    assert err <= bound, f"{msg}: |a - e| = {err:.3g} > {bound:.3g} (|e| = {float(e.norm()):.3g})"


def random_batch(B=3, T=6, seed=0, drop=0.2):
    g = torch.Generator().manual_seed(seed)
    x = 0.5 * torch.randn(B, T, len(MARKERS), 3, generator=g, dtype=torch.float64)
    mask = torch.rand(B, T, len(MARKERS), generator=g) > drop
    x = x * mask[..., None]
    return {"x": x, "xdot": torch.gradient(x, spacing=0.005, dim=1)[0] * mask[..., None],
            "mask": mask, "index": torch.arange(B)}


def test_encoder_ignores_masked_values_and_lab_position(skeleton):
    torch.manual_seed(0)
    model = GaitVAE(ModelConfig(kind="kinematic", **TINY), skeleton).eval()
    b = random_batch()
    mu, logvar = model.encode(b["x"], b["xdot"], b["mask"])
    assert mu.shape == logvar.shape == (3, 4)
    garbage = b["x"] + 7.0 * (~b["mask"])[..., None]  # change only the masked entries
    mu2, _ = model.encode(garbage, b["xdot"], b["mask"])
    torch.testing.assert_close(mu, mu2)
    shifted = (b["x"] + torch.tensor([3.0, -2.0, 0.0], dtype=torch.float64)) * b["mask"][..., None]
    mu3, _ = model.encode(shifted, b["xdot"], b["mask"])
    assert_close_f32(mu3, mu, msg="mu after a shift of 3 m")
    # but the data itself matters
    mu4, _ = model.encode(b["x"] * 1.5, b["xdot"], b["mask"])
    assert not torch.allclose(mu, mu4)


def test_kinematic_decode_shapes_and_scaling_fits_translation(skeleton):
    torch.manual_seed(0)
    model = GaitVAE(ModelConfig(kind="kinematic", scaling="translation", **TINY), skeleton)
    z = torch.randn(2, 4)
    raw = model.decode(z, 7)
    assert raw.x_hat.shape == (2, 7, 20, 3) and raw.xdot_hat.shape == (2, 7, 20, 3)
    assert raw.state is None and raw.alpha is None
    # data = the decoded markers shifted: the translation fit recovers the shift exactly
    shift = torch.tensor([[1.0, 2.0, 0.1], [-3.0, 0.5, 0.0]], dtype=torch.float64)
    x = raw.x_hat.detach() + shift[:, None, None]
    mask = torch.ones(2, 7, 20, dtype=torch.bool)
    fit = model.decode(z, 7, x=x, mask=mask)
    torch.testing.assert_close(fit.gamma, shift)
    assert float(rmse_cm(x, fit.x_hat, mask).max()) < 1e-9


@pytest.mark.parametrize("seed", [0, 1])
def test_initializer_valid_for_random_z(skeleton, seed):
    torch.manual_seed(seed)
    model = GaitVAE(ModelConfig(kind="physics", **TINY), skeleton)
    with torch.no_grad():  # make the network's outputs large so the bounds, not luck, hold
        for p in model.initializer.net.parameters():
            p.mul_(300.0)
    z = 3.0 * torch.randn(32, 4)
    s0 = model.initializer(z).detach().numpy()
    L = skeleton.layout
    q = s0[:, :L.nq]
    assert np.all(q[:, L.joint_q] > skeleton.joint_lower) and np.all(q[:, L.joint_q] < skeleton.joint_upper)
    assert np.abs(q[:, L.joint_q] - skeleton.standing_q()[L.joint_q]).max() > 0.1  # not all standing
    assert np.all(np.abs(q[:, L.base_rpy_q] - skeleton.standing_q()[L.base_rpy_q]) <= 0.3 + 1e-12)
    v = s0[:, L.nq:]
    assert np.all(np.abs(v[:, L.joint_v]) <= 3.0) and np.all(np.abs(v[:, L.base_v_v[0]]) <= 2.0)
    plant = skeleton.plant
    ctx = plant.CreateDefaultContext()
    for qb in q:  # independent check: every foot sphere's lowest point at or above the ground
        plant.SetPositions(ctx, qb)
        lows = [plant.EvalBodyPoseInWorld(ctx, plant.get_body(s.body_index)).multiply(s.p_BS)[2]
                - s.radius for s in skeleton.foot_spheres]
        assert -1e-12 <= min(lows) <= 0.02 + 1e-12


def test_initializer_at_zero_output_is_standing(skeleton):
    model = GaitVAE(ModelConfig(kind="physics", **TINY), skeleton)
    with torch.no_grad():
        for p in model.initializer.net.parameters():
            p.zero_()
    s0 = model.initializer(torch.zeros(1, 4)).detach().numpy()[0]
    L = skeleton.layout
    ref = skeleton.standing_q()
    np.testing.assert_allclose(s0[L.joint_q], ref[L.joint_q], atol=2e-3)
    np.testing.assert_allclose(s0[L.nq:], 0.0, atol=1e-12)


def test_lowest_foot_point_gradient_matches_finite_differences(skeleton):
    rng = np.random.default_rng(3)
    q = skeleton.standing_q() + 0.1 * rng.standard_normal(21)
    kin = (skeleton.plant, skeleton.plant.CreateDefaultContext(), skeleton.foot_spheres)
    qt = torch.tensor(q[None], requires_grad=True)
    LowestFootPoint.apply(qt, kin).sum().backward()
    h = 1e-6
    fd = np.array([(LowestFootPoint.apply(torch.tensor((q + h * e)[None]), kin)
                    - LowestFootPoint.apply(torch.tensor((q - h * e)[None]), kin)).item() / (2 * h)
                   for e in np.eye(21)])
    np.testing.assert_allclose(qt.grad[0].numpy(), fd, atol=1e-7)
    assert np.abs(fd).max() > 0.1


CADENCE = dict(condition=("cadence",), condition_mean=(110.0,), condition_scale=(10.0,))


@pytest.mark.parametrize("controller,clock", [("pd", "none"), ("mlp", "none"), ("mlp", "cadence")])
def test_controller_torques_bounded(skeleton, controller, clock):
    torch.manual_seed(0)
    cond = CADENCE if clock == "cadence" else {}
    model = GaitVAE(ModelConfig(kind="physics", controller=controller, clock=clock, **cond, **TINY),
                    skeleton)
    with torch.no_grad():
        for p in model.controller.parameters():
            p.mul_(100.0)
    s = torch.tensor(skeleton.standing_x())[None].repeat(16, 1) + torch.randn(16, 42, dtype=torch.float64)
    c = torch.randn(16, 1) if cond else None
    u = model.controller(s, 5 * torch.randn(16, 4), torch.rand(16), c).detach().numpy()
    assert u.shape == (16, 15) and u.dtype == np.float64
    assert np.all(np.abs(u) <= skeleton.torque_limit)
    assert np.abs(u).max() > 0.5 * skeleton.torque_limit.min()


def test_pd_controller_holds_standing_at_init(skeleton):
    """A fresh PD policy outputs torques toward the standing pose: zero at standing."""
    model = GaitVAE(ModelConfig(kind="physics", controller="pd", **TINY), skeleton)
    s = torch.tensor(skeleton.standing_x())[None]
    with torch.no_grad():
        for p in list(model.controller.target[-1].parameters()) + list(model.controller.policy[-1].parameters()):
            p.zero_()
        u = model.controller(s, torch.zeros(1, 4), torch.zeros(1))
    np.testing.assert_allclose(u.numpy(), 0.0, atol=3.0)  # logit clip of 1e-3 at the ankles


def test_gait_clock_runs_at_the_requested_cadence():
    """clock = "cadence": f = cadence / 120 Hz whatever z; the harmonics are those of
    φ₀ + 2π f t."""
    cfg = ModelConfig(clock="cadence", clock_harmonics=2, **CADENCE, **TINY)
    clock = GaitClock(cfg, 1)
    g = torch.Generator().manual_seed(0)
    z = torch.randn(3, 4, generator=g)
    c = (torch.tensor([[90.0], [110.0], [130.0]]) - 110.0) / 10.0
    phi0, f = clock(z, c)
    torch.testing.assert_close(f, torch.tensor([90.0, 110.0, 130.0]) / 120.0)
    t = torch.full((3,), 0.37)
    a = phi0 + 2 * math.pi * f * 0.37
    want = torch.stack([torch.sin(a), torch.sin(2 * a), torch.cos(a), torch.cos(2 * a)], -1)
    torch.testing.assert_close(clock.features(z, t, c), want)


def test_clock_config_is_validated():
    base = {"model": {"kind": "physics", **TINY}, "train": {"stages": [{"length": 8, "epochs": 1}]}}
    with pytest.raises(C.ConfigError, match=r"\[model\] clock = \"sundial\""):
        C.from_dict({**base, "model": {**base["model"], "clock": "sundial"}})
    with pytest.raises(C.ConfigError, match="unless \"cadence\" is in model.condition"):
        C.from_dict({**base, "model": {**base["model"], "clock": "cadence"}})


def test_gaussian_nll_and_kl_against_references():
    g = torch.Generator().manual_seed(0)
    x, xh = torch.randn(2, 4, 20, 3, generator=g, dtype=torch.float64), torch.randn(2, 4, 20, 3, generator=g, dtype=torch.float64)
    mask = torch.rand(2, 4, 20, generator=g) > 0.3
    got = gaussian_nll(x, xh, mask, math.log(0.3)).numpy()
    ref = -(norm.logpdf(x.numpy(), xh.numpy(), 0.3) * mask.numpy()[..., None]).sum(axis=(1, 2, 3))
    np.testing.assert_allclose(got, ref, rtol=1e-12)
    mu, logvar = torch.randn(5, 3, generator=g), torch.randn(5, 3, generator=g)
    q = torch.distributions.Normal(mu, torch.exp(0.5 * logvar))
    p = torch.distributions.Normal(torch.zeros(3), torch.ones(3))
    torch.testing.assert_close(kl_normal(mu, logvar), torch.distributions.kl_divergence(q, p).sum(-1))


def test_physics_decode_shapes(skeleton):
    torch.manual_seed(0)
    model = GaitVAE(ModelConfig(kind="physics", **TINY), skeleton)
    b = random_batch(B=2, T=4)
    b["x"] = b["x"] + torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64) * b["mask"][..., None]
    with Physics(workers=0) as ph:
        dec, mu, logvar = model(b, ph)
    assert dec.state.shape == (2, 4, 42) and dec.u.shape == (2, 3, 15)
    assert dec.x_hat.shape == (2, 4, 20, 3) and dec.alpha.shape == (2, 3)
    assert dec.state.dtype == torch.float64 and dec.x_hat.requires_grad
    assert dec.p_WCcm.shape == (2, 4, 3) and dec.p_WCcm.requires_grad


def test_vgrf_regulariser_is_the_squared_excess_over_the_threshold(skeleton):
    """A centre of mass on a parabola of vertical acceleration a has F_z = m (g + a); the
    penalty is relu(1 + a/g − vgrf_max)², zero below the threshold, and its gradient flows."""
    dt, T = skeleton.dt, 12
    t = torch.arange(T, dtype=torch.float64) * dt
    a = torch.tensor([2.0 * GRAVITY, 0.1 * GRAVITY], dtype=torch.float64)  # 3 and 1.1 BW
    com = torch.zeros(2, T, 3, dtype=torch.float64)
    com[..., 2] = 0.9 + 0.5 * a[:, None] * t ** 2
    com.requires_grad_(True)
    x = torch.zeros(2, T, 20, 3, dtype=torch.float64)
    dec = Decoded(x_hat=x, xdot_hat=x, p_WM=x, p_WFb=x[:, :, 0], state=torch.zeros(2, T, 42),
                  u=torch.zeros(2, T - 1, 15), p_WCcm=com)
    vgrf = regularisers(dec, skeleton, vgrf_max=1.3)["vgrf"]
    torch.testing.assert_close(vgrf, torch.tensor([(3.0 - 1.3) ** 2, 0.0], dtype=torch.float64))
    vgrf.sum().backward()
    assert com.grad[0].abs().sum() > 0 and com.grad[1].abs().sum() == 0


def test_learned_noise_converges_to_the_residual_scale(skeleton):
    """learn_sigma: minimising the loss over log σ alone gives σ² = mean squared residual of the
    valid entries (the Gaussian maximum-likelihood estimate), for x and ẋ separately."""
    b = random_batch(B=3, T=8, seed=4, drop=0.3)
    g = torch.Generator().manual_seed(9)
    m = b["mask"][..., None]
    x_hat = b["x"] + 0.02 * torch.randn(b["x"].shape, generator=g, dtype=torch.float64)
    xd_hat = b["xdot"] + 0.3 * torch.randn(b["x"].shape, generator=g, dtype=torch.float64)
    dec = Decoded(x_hat=x_hat, xdot_hat=xd_hat, p_WM=x_hat, p_WFb=x_hat[:, :, 0])
    mu = logvar = torch.zeros(3, 4)
    noise = LearnedNoise(0.01, 0.1)
    opt = torch.optim.LBFGS(noise.parameters(), lr=1.0, max_iter=100, tolerance_grad=1e-14,
                            tolerance_change=1e-16, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss, _ = elbo_loss(b, dec, mu, logvar, LossConfig(learn_sigma=True), skeleton, 0, noise)
        loss.backward()
        return loss

    opt.step(closure)
    # each sequence's NLL is divided by its valid count, so the stationary point is
    # σ² = mean over sequences of (sum of squared residuals / valid count)
    n = 3 * b["mask"].sum(dim=(1, 2)).to(torch.float64)
    for est, hat, want in ((noise.log_sigma_x, x_hat, b["x"]), (noise.log_sigma_xdot, xd_hat, b["xdot"])):
        r2 = (((hat - want) ** 2) * m).sum(dim=(1, 2, 3))
        sigma2 = float((r2 / n).mean())
        assert math.isclose(math.exp(2 * est.item()), sigma2, rel_tol=1e-6)
    assert 0.017 < math.exp(noise.log_sigma_x.item()) < 0.023
    assert 0.26 < math.exp(noise.log_sigma_xdot.item()) < 0.34

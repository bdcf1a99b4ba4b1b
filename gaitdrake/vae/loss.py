"""The negative ELBO and the regularisers, per sequence, averaged over the batch.

For sequence i with valid entries V_i (mask true, 3 coordinates each):
    nll_x_i    = Σ_{V_i} ½ [(x − x̂)² / σ_x² + log 2π σ_x²]        (same for ẋ with σ_ẋ)
    kl_i       = ½ Σ_k (μ² + σ² − 1 − log σ²)
    loss_i     = (nll_x_i + nll_ẋ_i + w_kl kl_i) / |V_i| + regularisers
    loss       = mean_i loss_i
Dividing by |V_i| makes the loss a per-datum ELBO whose scale does not change with the
curriculum's window length. The batch mean is linear in the sequences, so averaging the
gradients of equal data-parallel shards gives exactly the gradient of the global batch.

Observation noise: fixed σ_x, σ_ẋ (LossConfig), or learned log σ per quantity (`LearnedNoise`),
initialised at the configured values.

Regularisers (physics model only; zero for the kinematic baseline):
    limit:   mean over steps of Σ_j relu(q_j − hi_j)² + relu(lo_j − q_j)²   (rad²)
    power:   mean over steps of Σ_j |τ_j q̇_j| / (m g · 1 m/s)                (dimensionless)
    dtorque: mean over steps of Σ_j ((τ_{t+1} − τ_t) / τ_max_j)²
    vgrf:    mean over steps of relu(F_z,t / (m g) − vgrf_max)²   (body weights²)

vgrf penalises stomping. The only external forces are gravity and the ground, so the total
vertical ground reaction follows from the simulated centre of mass c_z:
    F_z,t / (m g) = 1 + (c_z,t+1 − 2 c_z,t + c_z,t−1) / (g dt²),
the impulse of the step between frames t and t+1 (semi-implicit Euler; a test checks it
against the simulator's contact forces). It needs no contact-force derivatives, only the centre
of mass's Jacobian, and it is an exact function of the simulated positions.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from gaitdrake.body.skeleton import GRAVITY


class LearnedNoise(nn.Module):
    """Learned observation noise: log σ_x (m) and log σ_ẋ (m/s), scalar each."""

    def __init__(self, sigma_x: float, sigma_xdot: float):
        super().__init__()
        self.log_sigma_x = nn.Parameter(torch.tensor(math.log(sigma_x), dtype=torch.float64))
        self.log_sigma_xdot = nn.Parameter(torch.tensor(math.log(sigma_xdot), dtype=torch.float64))


def gaussian_nll(x, x_hat, mask, log_sigma) -> torch.Tensor:
    """x, x_hat [B,T,M,3], mask [B,T,M] -> [B] summed NLL over valid entries (nats)."""
    m = mask.to(x_hat.dtype)[..., None]
    r2 = ((x.to(x_hat.dtype) - x_hat) ** 2) * m
    log_sigma = torch.as_tensor(log_sigma, dtype=x_hat.dtype)
    per = 0.5 * r2 * torch.exp(-2 * log_sigma) + (log_sigma + 0.5 * math.log(2 * math.pi)) * m
    return per.sum(dim=(1, 2, 3))


def kl_normal(mu, logvar) -> torch.Tensor:
    """KL(N(μ, diag σ²) || N(0, I)): μ, log σ² [B, K] -> [B] (nats)."""
    return 0.5 * (mu ** 2 + logvar.exp() - 1 - logvar).sum(-1)


def kl_weight(cfg, iteration: int) -> float:
    """Linear warm-up of the KL weight over cfg.kl_warmup iterations."""
    if cfg.kl_warmup <= 0:
        return cfg.kl_weight
    return cfg.kl_weight * min(1.0, (iteration + 1) / cfg.kl_warmup)


def vgrf_bw(p_WCcm: torch.Tensor, dt: float) -> torch.Tensor:
    """p_WCcm [B, T, 3] (m), frames dt (s) apart -> [B, T − 2] total vertical ground reaction
    (body weights) between frames 1..T−2 and the next, from the centre of mass's acceleration."""
    cz = p_WCcm[..., 2]
    return 1.0 + (cz[:, 2:] - 2 * cz[:, 1:-1] + cz[:, :-2]) / (GRAVITY * dt * dt)


def regularisers(dec, skeleton, vgrf_max: float) -> dict[str, torch.Tensor]:
    """Physics regularisers [B] each (see module docstring); zeros without a rollout.
    vgrf_max (body weights): the stomping threshold, LossConfig.vgrf_max."""
    B = dec.x_hat.shape[0]
    if dec.state is None:
        z = dec.x_hat.new_zeros(B)
        return {"limit": z, "power": z, "dtorque": z, "vgrf": z}
    L = skeleton.layout
    q = dec.state[..., L.joint_q]
    qd = dec.state[:, :-1, L.nq + L.joint_v]
    lo = torch.as_tensor(skeleton.joint_lower, dtype=q.dtype)
    hi = torch.as_tensor(skeleton.joint_upper, dtype=q.dtype)
    limit = (torch.relu(q - hi) ** 2 + torch.relu(lo - q) ** 2).sum(-1).mean(-1)
    power = (dec.u * qd).abs().sum(-1).mean(-1) / skeleton.weight_n
    tau = torch.as_tensor(skeleton.torque_limit, dtype=q.dtype)
    du = dec.u[:, 1:] - dec.u[:, :-1]
    dtorque = ((du / tau) ** 2).sum(-1).mean(-1) if du.shape[1] else dec.u.new_zeros(B)
    vgrf = dec.x_hat.new_zeros(B)
    if dec.p_WCcm is not None and dec.p_WCcm.shape[1] > 2:
        vgrf = (torch.relu(vgrf_bw(dec.p_WCcm, skeleton.dt) - vgrf_max) ** 2).mean(-1)
    return {"limit": limit, "power": power, "dtorque": dtorque, "vgrf": vgrf}


def elbo_loss(batch, dec, mu, logvar, cfg, skeleton, iteration: int = 0,
              noise: LearnedNoise | None = None) -> tuple[torch.Tensor, dict[str, float]]:
    """The training objective (scalar) and its terms (floats, batch means, for the logs).

    batch: dict(x, xdot [B,T,M,3], mask [B,T,M][, xdot_mask [B,T,M]]); dec: gaitdrake.vae.model.Decoded;
    cfg: gaitdrake.vae.config.LossConfig.
    """
    mask = batch["mask"]
    if noise is not None:
        ls_x, ls_xd = noise.log_sigma_x, noise.log_sigma_xdot
    else:
        ls_x, ls_xd = math.log(cfg.sigma_x), math.log(cfg.sigma_xdot)
    n_valid = (3 * mask.sum(dim=(1, 2))).to(dec.x_hat.dtype).clamp(min=1)
    nll_x = gaussian_nll(batch["x"], dec.x_hat, mask, ls_x)
    # velocities near gaps are unknown to the data's differentiator: its own mask, when given
    nll_xd = gaussian_nll(batch["xdot"], dec.xdot_hat, batch.get("xdot_mask", mask), ls_xd)
    kl = kl_normal(mu, logvar).to(dec.x_hat.dtype)
    w = kl_weight(cfg, iteration)
    reg = regularisers(dec, skeleton, cfg.vgrf_max)
    per_seq = ((nll_x + nll_xd + w * kl) / n_valid + cfg.w_limit * reg["limit"]
               + cfg.w_power * reg["power"] + cfg.w_dtorque * reg["dtorque"]
               + cfg.w_vgrf * reg["vgrf"])
    loss = per_seq.mean()
    with torch.no_grad():
        terms = _terms(loss, nll_x, nll_xd, kl, n_valid, w, reg, batch, dec)
    return loss, terms


def _terms(loss, nll_x, nll_xd, kl, n_valid, w, reg, batch, dec) -> dict[str, float]:
    return {"loss": float(loss), "nll_x": float((nll_x / n_valid).mean()),
            "nll_xdot": float((nll_xd / n_valid).mean()), "kl": float(kl.mean()), "kl_weight": w,
            **{k: float(v.mean()) for k, v in reg.items()},
            "rmse_cm": float(rmse_cm(batch["x"], dec.x_hat, batch["mask"]).mean())}


def rmse_cm(x, x_hat, mask) -> torch.Tensor:
    """Per-sequence marker RMSE (cm): sqrt(mean over valid (t, m) of ‖x̂ − x‖²). -> [B]."""
    m = mask.to(x_hat.dtype)
    d2 = ((x.to(x_hat.dtype) - x_hat) ** 2).sum(-1) * m
    return 100 * torch.sqrt(d2.sum(dim=(1, 2)) / m.sum(dim=(1, 2)).clamp(min=1)).detach()


def rmse_cm_per_marker(x, x_hat, mask) -> torch.Tensor:
    """Per-sequence, per-marker RMSE (cm) [B, M]; NaN for a marker never measured."""
    m = mask.to(x_hat.dtype)
    d2 = ((x.to(x_hat.dtype) - x_hat) ** 2).sum(-1) * m
    n = m.sum(dim=1)
    out = 100 * torch.sqrt(d2.sum(dim=1) / n.clamp(min=1))
    return torch.where(n > 0, out, torch.full_like(out, float("nan"))).detach()

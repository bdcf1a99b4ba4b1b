"""The physics-decoder VAE (and its kinematic baseline), in one file.

    z ~ q(z | x, ẋ[, c]) = N(μ, diag σ²)                       Encoder (TransformerEncoder)
    s₀ = f_init(z[, c])                                         Initializer (bounded, valid)
    u_t = f_ctrl(s_t, PE(z; t)[, c])                           Controller (torques ≤ limits)
    s_{t+1} = Drake SAP step(s_t, u_t)                          gaitdrake.physics.bridge.Physics.step
    p_t = marker FK(q_t);  x̂ = α(p − p_fb) + β p_fb + γ        gaitdrake.body.scaling.fit / apply

Shapes: B batch, T frames (T − 1 simulator steps of dt), M = 20 markers (skeleton.MARKERS order).
The physics boundary (states, torques, markers) is float64; the networks are float32.

Controller "mlp" (the default; studies/reconstruction.py compares the two):
u = τ_max tanh(MLP(s, z, t)). Controller "pd": joint targets q*(z, t[, c]) strictly inside the
joint limits plus a state-feedback feedforward τ_ff(s, z, t),
u = τ_max tanh((k_p (q* − q) − k_d q̇ + τ_ff) / τ_max). At initialisation the heads output
(almost) zero: the PD policy holds the standing pose, the MLP policy applies no torque.

Gait clock (`clock`, physics model): "none" gives the controller sinusoids of the time since
the window's start only, so it must infer the gait phase from the state. "cadence" adds the
harmonics sin/cos(k φ_t), k = 1..clock_harmonics, of a gait phase φ_t = φ₀(z) + 2π f t whose
stride frequency f = cadence / 120 Hz (a step is half a stride; cadence in steps/min) comes from
the condition, so that a requested cadence sets the rate of the controller's clock (style
transfer).

kind = "kinematic": the same encoder, decoder = MLP(z, PE(t)[, c]) → marker positions around the
standing template, then the same scaling fit; no physics.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from pydrake.multibody.tree import JacobianWrtVariable
from torch import nn

from gaitdrake.body import scaling
from gaitdrake.body.skeleton import MARKERS, PELVIS_MARKERS, MarkerKinematics, Subject
from gaitdrake.body.skeleton import load as load_skeleton
from gaitdrake.vae.config import ModelConfig


def mlp(n_in: int, n_out: int, hidden: int, depth: int, last_gain: float = 1e-2) -> nn.Sequential:
    """depth hidden layers of width `hidden` (SiLU); the last layer starts small so that a fresh
    decoder outputs the reference (standing) behaviour."""
    layers, d = [], n_in
    for _ in range(depth):
        layers += [nn.Linear(d, hidden), nn.SiLU()]
        d = hidden
    last = nn.Linear(d, n_out)
    with torch.no_grad():
        last.weight.mul_(last_gain)
        last.bias.zero_()
    return nn.Sequential(*layers, last)


def sinusoids(t: torch.Tensor, n: int, p_min: float, p_max: float) -> torch.Tensor:
    """t: [...] times (s) -> [..., 2n] features sin/cos(2π t / P_k), P_k geometric in [p_min, p_max]."""
    periods = torch.logspace(math.log10(p_min), math.log10(p_max), n, dtype=t.dtype, device=t.device)
    a = 2 * math.pi * t[..., None] / periods
    return torch.cat([torch.sin(a), torch.cos(a)], dim=-1)


def frame_encoding(T: int, d: int) -> torch.Tensor:
    """[T, d] the Transformer's sinusoidal positional encoding of frame indices (Vaswani et al.)."""
    pos = torch.arange(T, dtype=torch.float32)[:, None]
    div = torch.exp(torch.arange(0, d, 2, dtype=torch.float32) * (-math.log(10000.0) / d))
    pe = torch.zeros(T, d)
    pe[:, 0::2] = torch.sin(pos * div)
    pe[:, 1::2] = torch.cos(pos * div)[:, : d // 2]
    return pe


class Encoder(nn.Module):
    """(x [B,T,M,3] m, ẋ [B,T,M,3] m/s, mask [B,T,M] bool[, c [B,C]]) -> μ, log σ² [B, z_dim].

    Positions are taken relative to the window's first-frame marker centroid (so z does not
    encode where in the lab the subject walks); masked entries are zeroed and the mask is an
    input channel; frames with no valid marker are padding; mean-pooled over valid frames.
    """

    def __init__(self, cfg: ModelConfig, n_markers: int, n_cond: int):
        super().__init__()
        self.inp = nn.Linear(7 * n_markers, cfg.d_model)
        layer = nn.TransformerEncoderLayer(cfg.d_model, cfg.n_heads, cfg.d_ff, cfg.dropout,
                                           batch_first=True, norm_first=True)
        self.transformer = nn.TransformerEncoder(layer, cfg.n_layers, enable_nested_tensor=False)
        self.head = nn.Linear(cfg.d_model + n_cond, 2 * cfg.z_dim)
        self.d_model = cfg.d_model

    def forward(self, x, xdot, mask, c=None):
        m = mask.to(torch.float32)[..., None]
        x, xdot = x.to(torch.float32) * m, xdot.to(torch.float32) * m
        first = m[:, :1].sum(dim=(1, 2))  # [B, 1] valid markers in frame 0
        whole = m.sum(dim=(1, 2))
        centre = torch.where(first > 0, x[:, :1].sum(dim=(1, 2)) / first.clamp(min=1),
                             x.sum(dim=(1, 2)) / whole.clamp(min=1))  # [B, 3]
        rel = (x - centre[:, None, None]) * m
        B, T = x.shape[:2]
        h = self.inp(torch.cat([rel, xdot, m], dim=-1).reshape(B, T, -1))
        h = h + frame_encoding(T, self.d_model).to(h)
        pad = ~mask.any(dim=-1)  # [B, T]
        h = self.transformer(h, src_key_padding_mask=pad)
        w = (~pad).to(h.dtype)[..., None]
        pooled = (h * w).sum(1) / w.sum(1).clamp(min=1)
        if c is not None:
            pooled = torch.cat([pooled, c], dim=-1)
        mu, logvar = self.head(pooled).chunk(2, dim=-1)
        return mu, logvar.clamp(-12.0, 6.0)


class LowestFootPoint(torch.autograd.Function):
    """q [B, 21] f64 -> [B] height of the lowest foot-sphere point (m), with its exact gradient
    (translational Jacobian of the lowest point; piecewise smooth, exact almost everywhere)."""

    @staticmethod
    def forward(ctx, q, kin):
        plant, pctx, spheres = kin
        out = np.empty(q.shape[0])
        J = np.empty((q.shape[0], q.shape[1]))
        for b, qb in enumerate(q.detach().cpu().numpy()):
            plant.SetPositions(pctx, qb)
            heights = [plant.EvalBodyPoseInWorld(pctx, plant.get_body(s.body_index)).multiply(s.p_BS)[2]
                       - s.radius for s in spheres]
            k = int(np.argmin(heights))
            out[b] = heights[k]
            s = spheres[k]
            frame = plant.get_body(s.body_index).body_frame()
            J[b] = plant.CalcJacobianTranslationalVelocity(
                pctx, JacobianWrtVariable.kQDot, frame, s.p_BS, plant.world_frame(),
                plant.world_frame())[2]
        ctx.save_for_backward(torch.from_numpy(J))
        return torch.from_numpy(out).to(q)

    @staticmethod
    def backward(ctx, g):
        (J,) = ctx.saved_tensors
        return g[:, None] * J.to(g), None


class Initializer(nn.Module):
    """(z [B, z_dim][, c]) -> s₀ [B, 42] f64, always a valid state.

    Joint angles lo + (hi − lo)·(ε + (1 − 2ε)·sigmoid(h + logit(standing))), ε = 1e-3: strictly
    inside the limits, and the standing pose at h = 0. Pelvis roll/pitch/yaw: standing ± init_rpy_max·tanh. Pelvis x, y:
    standing. Pelvis z: lifted so the lowest foot point is clearance ∈ (0, init_clearance_max)
    above the ground. Velocities: bounded by tanh.
    """

    def __init__(self, cfg: ModelConfig, skeleton, n_cond: int):
        super().__init__()
        L = skeleton.layout
        self.cfg, self.L = cfg, L
        self.net = mlp(cfg.z_dim + n_cond, 15 + 3 + 1 + L.nv, cfg.hidden, cfg.depth)
        q_stand = skeleton.standing_q()
        lo, hi = skeleton.joint_lower, skeleton.joint_upper
        frac = np.clip(((q_stand[L.joint_q] - lo) / (hi - lo) - 1e-3) / 0.998, 1e-4, 1 - 1e-4)
        self.register_buffer("q_stand", torch.from_numpy(q_stand))
        self.register_buffer("lo", torch.from_numpy(lo))
        self.register_buffer("span", torch.from_numpy(hi - lo))
        self.register_buffer("logit0", torch.from_numpy(np.log(frac / (1 - frac))))
        vmax = np.zeros(L.nv)
        vmax[L.joint_v] = cfg.init_qd_max
        vmax[L.base_w_v] = cfg.init_w_max
        vmax[L.base_v_v] = cfg.init_v_max
        self.register_buffer("v_max", torch.from_numpy(vmax))
        plant = skeleton.plant
        self._kin = (plant, plant.CreateDefaultContext(), skeleton.foot_spheres)

    def forward(self, z, c=None):
        L = self.L
        h = self.net(z if c is None else torch.cat([z, c], -1)).to(torch.float64)
        B = z.shape[0]
        q = self.q_stand.expand(B, -1).clone()
        # the 1e-3 margin keeps angles strictly inside the limits even where sigmoid saturates
        q[:, L.joint_q] = self.lo + self.span * (1e-3 + 0.998 * torch.sigmoid(h[:, :15] + self.logit0))
        q[:, L.base_rpy_q] = q[:, L.base_rpy_q] + self.cfg.init_rpy_max * torch.tanh(h[:, 15:18])
        q0 = q.clone()
        q0[:, L.base_xyz_q[2]] = 0.0
        lowest = LowestFootPoint.apply(q0, self._kin)  # with the pelvis origin at z = 0
        clearance = self.cfg.init_clearance_max * torch.sigmoid(h[:, 18] - 4.0)
        q[:, L.base_xyz_q[2]] = clearance - lowest
        v = self.v_max * torch.tanh(h[:, 19:])
        return torch.cat([q, v], dim=-1)


class GaitClock(nn.Module):
    """(z [B, z_dim], c [B, C]) -> (φ₀ [B] rad, f [B] Hz): the gait phase φ_t = φ₀ + 2π f t of
    the controller's clock, f = cadence / 120 Hz from the (standardised) condition c. φ₀ is the
    angle of a 2-vector decoded from z (it starts at (1, 0), away from the origin where the
    angle is undefined)."""

    def __init__(self, cfg: ModelConfig, n_cond: int):
        super().__init__()
        self.cfg = cfg
        self.offset = nn.Linear(cfg.z_dim + n_cond, 2)
        with torch.no_grad():
            self.offset.weight.mul_(0.1)
            self.offset.bias.copy_(torch.tensor([1.0, 0.0]))
        self.k_cad = list(cfg.condition).index("cadence")

    def forward(self, z, c):
        o = self.offset(torch.cat([z, c], -1))
        phi0 = torch.atan2(o[:, 1], o[:, 0])
        k = self.k_cad
        cadence = c[:, k] * self.cfg.condition_scale[k] + self.cfg.condition_mean[k]
        return phi0, cadence / 120.0

    def features(self, z, t, c):
        """t [B] s -> [B, 2 clock_harmonics] sin/cos(k φ_t), k = 1..clock_harmonics."""
        phi0, f = self(z, c)
        k = torch.arange(1, self.cfg.clock_harmonics + 1, dtype=torch.float32)
        a = (phi0 + 2 * math.pi * f * t.to(torch.float32))[:, None] * k
        return torch.cat([torch.sin(a), torch.cos(a)], dim=-1)


class Controller(nn.Module):
    """(s [B, 42] f64, z [B, z_dim], t [B] s[, c]) -> u [B, 15] f64 joint torques (N m),
    |u_j| < torque_limit_j. See the module docstring for the "pd" and "mlp" forms."""

    def __init__(self, cfg: ModelConfig, skeleton, n_cond: int):
        super().__init__()
        L = skeleton.layout
        self.cfg, self.L = cfg, L
        n_t = 2 * cfg.t_freqs + (2 * cfg.clock_harmonics if cfg.clock != "none" else 0)
        n_s = 15 + 3 + 1 + L.nv
        self.clock = GaitClock(cfg, n_cond) if cfg.clock != "none" else None
        tau = skeleton.torque_limit
        self.register_buffer("tau", torch.from_numpy(tau))
        self.register_buffer("kp", torch.from_numpy(cfg.kp * tau / tau.max()))
        q_stand = skeleton.standing_q()
        self.register_buffer("q_stand", torch.from_numpy(q_stand))
        lo, hi = skeleton.joint_lower, skeleton.joint_upper
        frac = np.clip((q_stand[L.joint_q] - lo) / (hi - lo), 1e-3, 1 - 1e-3)
        self.register_buffer("lo", torch.from_numpy(lo))
        self.register_buffer("span", torch.from_numpy(hi - lo))
        self.register_buffer("logit0", torch.from_numpy(np.log(frac / (1 - frac))))
        if cfg.controller == "pd":
            self.target = mlp(cfg.z_dim + n_t + n_cond, 15, cfg.hidden, cfg.depth)
        self.policy = mlp(n_s + cfg.z_dim + n_t + n_cond, 15, cfg.hidden, cfg.depth)

    def features(self, s):
        """s [B, 42] -> [B, 40] float32: joint angles from standing, pelvis attitude and height,
        velocities/10. Horizontal position is left out: the policy is translation invariant."""
        L = self.L
        q, v = s[:, :L.nq], s[:, L.nq:]
        f = torch.cat([q[:, L.joint_q] - self.q_stand[L.joint_q], q[:, L.base_rpy_q],
                       q[:, L.base_xyz_q[2:]] - self.q_stand[L.base_xyz_q[2:]], 0.1 * v], dim=-1)
        return f.to(torch.float32)

    def time_features(self, z, t, c=None):
        """t [B] s -> [B, n_t]: sinusoids of t, then the gait clock's harmonics (if any)."""
        g = self.cfg
        f = sinusoids(t.to(torch.float32), g.t_freqs, g.t_period_min, g.t_period_max)
        return f if self.clock is None else torch.cat([f, self.clock.features(z, t, c)], -1)

    def joint_targets(self, z, t, c=None):
        """(z [B, z_dim], t [B] s) -> q* [B, 15] (rad), strictly inside the joint limits."""
        inp = [z, self.time_features(z, t, c)] + ([c] if c is not None else [])
        a = self.target(torch.cat(inp, -1)).to(torch.float64)
        return self.lo + self.span * torch.sigmoid(a + self.logit0)

    def forward(self, s, z, t, c=None):
        L = self.L
        inp = [self.features(s), z, self.time_features(z, t, c)] + ([c] if c is not None else [])
        a = self.policy(torch.cat(inp, -1)).to(torch.float64)
        if self.cfg.controller == "mlp":
            return self.tau * torch.tanh(a)
        q, qd = s[:, L.joint_q], s[:, L.nq + L.joint_v]
        ff = self.cfg.ff_fraction * self.tau * torch.tanh(a)
        pd = self.kp * (self.joint_targets(z, t, c) - q) - self.cfg.kd * qd
        return self.tau * torch.tanh((pd + ff) / self.tau)


class KinematicDecoder(nn.Module):
    """(z [B, z_dim], t [T] s[, c]) -> p_WM [B, T, M, 3] (m): standing template + MLP offsets."""

    def __init__(self, cfg: ModelConfig, template: np.ndarray, n_cond: int):
        super().__init__()
        self.cfg = cfg
        self.register_buffer("template", torch.from_numpy(template))
        self.net = mlp(cfg.z_dim + 2 * cfg.t_freqs + n_cond, template.size, cfg.hidden, cfg.depth,
                       last_gain=1.0)

    def forward(self, z, t, c=None):
        B, T = z.shape[0], t.shape[0]
        c_ = self.cfg
        feats = [z[:, None].expand(B, T, -1),
                 sinusoids(t, c_.t_freqs, c_.t_period_min, c_.t_period_max)[None].expand(B, T, -1)]
        if c is not None:
            feats.append(c[:, None].expand(B, T, -1))
        out = self.net(torch.cat(feats, -1)).to(torch.float64)
        return self.template + 0.1 * out.reshape(B, T, *self.template.shape)


@dataclass
class Decoded:
    """A decoded batch. x_hat, p_WM, xdot_hat: [B, T, M, 3] (m, m/s); p_WFb [B, T, 3] (m);
    state [B, T, 42], u [B, T−1, 15] (N m) and the simulated whole-body centre of mass
    p_WCcm [B, T, 3] (m) for the physics model (None for the baseline); alpha, beta, gamma
    [B, 3] the scaling (None when no data was given)."""

    x_hat: torch.Tensor
    xdot_hat: torch.Tensor
    p_WM: torch.Tensor
    p_WFb: torch.Tensor
    state: torch.Tensor | None = None
    u: torch.Tensor | None = None
    alpha: torch.Tensor | None = None
    beta: torch.Tensor | None = None
    gamma: torch.Tensor | None = None
    p_WCcm: torch.Tensor | None = None


class GaitVAE(nn.Module):
    """The VAE. `physics` (a gaitdrake.physics.bridge.Physics) is passed to decode, not owned, so that
    a checkpoint holds only parameters and config."""

    def __init__(self, cfg: ModelConfig, skeleton=None):
        super().__init__()
        if skeleton is None:
            skeleton = load_skeleton(Subject(cfg.height_m, cfg.mass_kg), cfg.dt)
        self.cfg, self.skeleton = cfg, skeleton
        n_cond = len(cfg.condition)
        if len(cfg.condition_mean) != n_cond or len(cfg.condition_scale) != n_cond:
            raise ValueError(f"model.condition {cfg.condition} needs one condition_mean and one "
                             f"condition_scale per name")
        self.encoder = Encoder(cfg, len(MARKERS), n_cond)
        template = MarkerKinematics(skeleton).positions(skeleton.standing_q())
        self.pelvis_idx = [MARKERS.index(m) for m in PELVIS_MARKERS]
        if cfg.kind == "physics":
            self.initializer = Initializer(cfg, skeleton, n_cond)
            self.controller = Controller(cfg, skeleton, n_cond)
        else:
            self.kinematic = KinematicDecoder(cfg, template, n_cond)

    def condition(self, batch: dict) -> torch.Tensor | None:
        """The standardised condition [B, C] from batch fields (e.g. cadence in steps/min)."""
        if not self.cfg.condition:
            return None
        cols = [(torch.as_tensor(batch[k], dtype=torch.float32) - m) / s for k, m, s in
                zip(self.cfg.condition, self.cfg.condition_mean, self.cfg.condition_scale)]
        # a window without a detected cycle has NaN cadence: give it the population mean
        return torch.nan_to_num(torch.stack(cols, dim=-1), nan=0.0)

    def encode(self, x, xdot, mask, c=None):
        """x, ẋ [B, T, M, 3] (m, m/s), mask [B, T, M] -> μ, log σ² [B, z_dim]."""
        return self.encoder(x, xdot, mask, c)

    @staticmethod
    def reparameterize(mu, logvar, eps=None):
        """z = μ + σ ε; ε [B, z_dim] given (the trainer draws it per window, so that training
        does not depend on how a batch is sharded) or from torch's global generator."""
        eps = torch.randn_like(mu) if eps is None else eps.to(mu)
        return mu + torch.exp(0.5 * logvar) * eps

    def rollout(self, z, frames: int, physics, c=None):
        """Simulate: z [B, z_dim] -> state [B, frames, 42] f64, u [B, frames − 1, 15] (N m)."""
        s = self.initializer(z, c)
        states, torques = [s], []
        for k in range(frames - 1):
            t = torch.full((z.shape[0],), k * self.cfg.dt)
            u = self.controller(s, z, t, c)
            s = physics.step(s, u, t=k)
            states.append(s)
            torques.append(u)
        return torch.stack(states, 1), torch.stack(torques, 1)

    def decode(self, z, frames: int, physics=None, x=None, mask=None, c=None) -> Decoded:
        """z [B, z_dim] -> Decoded over `frames` frames; with x [B,T,M,3] and mask [B,T,M] the
        markers are scaled to the data by the box-constrained fit (else x_hat = p_WM)."""
        B = z.shape[0]
        state = u = com = None
        if self.cfg.kind == "physics":
            if physics is None:
                raise ValueError("the physics model needs a gaitdrake.physics.bridge.Physics to decode")
            state, u = self.rollout(z, frames, physics, c)
            nq = self.skeleton.layout.nq
            p, com = physics.markers_and_com(state[..., :nq].reshape(B * frames, nq))
            p, com = p.reshape(B, frames, -1, 3), com.reshape(B, frames, 3)
            p_fb = state[..., self.skeleton.layout.base_xyz_q]
        else:
            t = torch.arange(frames, dtype=torch.float32) * self.cfg.dt
            p = self.kinematic(z, t, c)
            p_fb = p[:, :, self.pelvis_idx].mean(dim=2)
        alpha = beta = gamma = None
        x_hat = p
        if x is not None:
            alpha, beta, gamma = self.scale(p, p_fb, x, mask)
            x_hat = scaling.apply(p, p_fb, alpha, beta, gamma)
        xdot_hat = torch.gradient(x_hat, spacing=self.cfg.dt, dim=1)[0]
        return Decoded(x_hat, xdot_hat, p, p_fb, state, u, alpha, beta, gamma, com)

    def scale(self, p, p_fb, x, mask):
        """(α, β, γ) [B, 3] fitting p [B,T,M,3] (with floating base p_fb [B,T,3]) to x."""
        x = x.to(p.dtype)
        if self.cfg.scaling == "fit":
            return scaling.fit(p, p_fb, x, mask)
        m = mask.to(p.dtype)[..., None]
        gamma = ((x - p) * m).sum(dim=(1, 2)) / m.sum(dim=(1, 2)).clamp(min=1)
        one = torch.ones_like(gamma)
        return one, one, gamma

    def forward(self, batch: dict, physics=None, sample: bool = True, eps=None):
        """batch: dict(x, xdot [B,T,M,3], mask [B,T,M][, condition fields]) ->
        (Decoded, μ, log σ²). sample=False decodes the posterior mean (validation)."""
        x, xdot, mask = batch["x"], batch["xdot"], batch["mask"]
        c = self.condition(batch)
        mu, logvar = self.encode(x, xdot, mask, c)
        z = self.reparameterize(mu, logvar, eps) if sample else mu
        return self.decode(z, x.shape[1], physics, x, mask, c), mu, logvar

    def sample(self, n: int, frames: int, physics=None, condition: dict | None = None,
               generator: torch.Generator | None = None, z: torch.Tensor | None = None) -> Decoded:
        """n draws from the prior N(0, I) (with condition fields, e.g. {"cadence": 110.0}),
        decoded over `frames` frames, unscaled (simulated marker positions). z [n, z_dim]: given
        draws instead of new ones."""
        z = torch.randn(n, self.cfg.z_dim, generator=generator) if z is None else z
        c = None
        if self.cfg.condition:
            condition = condition or {}
            missing = [k for k in self.cfg.condition if k not in condition]
            if missing:
                raise ValueError(f"this model is conditioned on {self.cfg.condition}; give {missing}")
            c = self.condition({k: torch.full((n,), float(condition[k])) for k in self.cfg.condition})
        return self.decode(z, frames, physics, c=c)

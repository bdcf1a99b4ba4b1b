"""The exact Jacobian of one SAP step by the implicit function theorem, outside AutoDiffXd.

Drake's discrete plant takes a step by solving SAP's convex problem for the next velocity v,
whose optimality condition is the momentum balance (Castro et al. 2022; Drake's SapDriver,
SapModel, SapFrictionConeConstraint, SapLimitConstraint):

    F(v; q, v0, u) = A (v − v*) − Σᵢ Jᵢᵀ γᵢ = 0,    A = M(q) + dt D,
    A (v* − v0) = dt (B u + τ_g(q) − C(q, v0) v0 − D v0),
    γᵢ = Pᵢ(yᵢ),  yᵢ = Rᵢ⁻¹ (v̂ᵢ − Jᵢ v)                      (one γᵢ per constraint),

then q_next = q + dt N(q) v. Differentiating F = 0 gives ∂v/∂θ = −H⁻¹ ∂F/∂θ with
H = ∂F/∂v = A + Σ Jᵢᵀ (∂Pᵢ/∂y) Rᵢ⁻¹ Jᵢ, the Hessian SAP itself factors.

What this module replicates of Drake 1.51's model, and checks on every step:
- foot-sphere/ground point contacts (SapFrictionConeConstraint): J is the velocity Jacobian of
  the sphere's body point at Drake's contact point p_WC = (x_S, y_S, w_S (z_S − r)), with
  w_S = k_S / (k_S + k_G) (its Hertz weighting); φ = z_S − r; v̂ = (0, 0, −φ / (dt + τ));
  R = (σ w, σ w, max(β²/(4π²) w, 1 / (dt k (dt + τ)))), σ = 1e-3, β the plant's near-rigid
  threshold, k = k_S k_G / (k_S + k_G), τ = τ_S + τ_G, μ = 2 μ_S μ_G / (μ_S + μ_G), and the
  Delassus estimate w = ‖J diag(A)⁻¹ Jᵀ‖_F / 3. P is SAP's analytic projection onto the friction
  cone in the R norm (stiction, sliding, separation; a soft norm with ε = 1e-7).
  The γ computed from Drake's own v must equal the impulses Drake reports (ContactResults)
  to 1e-8 relative, or the step falls back to AutoDiffXd.
- joint limits (SapLimitConstraint): added by Drake's rule when a limit lies within
  q ± 2 dt max(|v0|, |v*|); g = q − q_lower (or q_upper − q), v̂ = −g / (2 dt),
  R = max(0.1²/(4π²) / A_kk, 1 / (2 dt² 10¹²)), γ = max(y, 0).
- anything else (a foot-foot contact, whose normal turns with q) makes the step fall back.
Every derivative of these, R's through w(q) included, enters ∂F/∂q. AutoDiffXd is used only
for the inverse dynamics M(q) a + C(q, v) v (seeded on the 18 q it depends on and the 21 v);
the contact Jacobians' and diag(M)'s q-derivatives are closed-form (gaitdrake.physics.tree_derivatives),
N(q)'s too (tree_derivatives.rpy_maps). All Drake calls are per element; the rest is numpy
batched over the elements (a call has a fixed cost, so larger batches pay less per element).

Tested against Drake's fully seeded AutoDiffXd step (tests/test_sap_ift.py: in contact, at
joint limits and in flight, at dt = 5 and 20 ms).
"""
from __future__ import annotations

import math

import numpy as np
from pydrake.autodiffutils import AutoDiffXd, ExtractGradient, InitializeAutoDiff
from pydrake.multibody.tree import JointIndex, MultibodyForces_

from gaitdrake.body.skeleton import BASE_JOINT
from gaitdrake.physics.tree_derivatives import TreeDerivatives, rpy_maps

SIGMA = 1.0e-3            # SapDriver: tangential regularisation, Rt = σ w
SOFT_NORM_EPS = 1.0e-7    # SapFrictionConeConstraint's soft norm ‖y_t‖ₛ = √(‖y_t‖² + ε²)
LIMIT_BETA = 0.1          # SapDriver::AddLimitConstraints: near-rigid parameter
LIMIT_STIFFNESS = 1.0e12  # ... stiffness (N m/rad), dissipation time scale = dt
LIMIT_WINDOW = 2.0        # ... window factor
GAMMA_RTOL = 1e-8         # our γ against Drake's reported impulses
RESIDUAL_RTOL = 1e-4      # the momentum residual at Drake's v, relative: far above SAP's
                          # solver tolerance, far below any constraint left out of the model


def _material(inspector, gid, name: str, default=None):
    props = inspector.GetProximityProperties(gid)
    if props.HasProperty("material", name):
        return props.GetProperty("material", name)
    if default is None:
        raise ValueError(f"geometry {inspector.GetName(gid)!r} has no material/{name}")
    return default


_EYE2, _EYE3 = np.eye(2), np.eye(3)


def project_cones(y: np.ndarray, mu: np.ndarray, Rt: np.ndarray, Rn: np.ndarray):
    """SAP's projection of y [c, 3] (tangential, tangential, normal) onto c friction cones in
    the R norm (R = diag(Rt, Rt, Rn)): returns γ [c, 3], ∂γ/∂y [c, 3, 3] and ∂γ/∂μ̂ [c, 3] with
    μ̂ = μ Rt / Rn, the projection's own dependence on R besides y's. Regions: stiction
    ‖y_t‖ₛ ≤ μ y_n (γ = y), sliding (γ on the cone), separation (γ = 0)."""
    yt, yn = y[:, :2], y[:, 2]
    yr = np.sqrt((yt * yt).sum(axis=1) + SOFT_NORM_EPS ** 2)
    mu_hat = mu * Rt / Rn
    stick = yr <= mu * yn
    slide = ~stick & (-mu_hat * yr < yn) & (yn < yr / mu)
    t = yt / yr[:, None]
    f = 1.0 / (1.0 + mu * mu_hat)
    gn = (yn + mu_hat * yr) * f
    dir_ = np.empty((len(mu), 3))
    dir_[:, :2], dir_[:, 2] = mu[:, None] * t, 1.0
    P = t[:, :, None] * t[:, None, :]
    dP = np.zeros((len(mu), 3, 3))
    dP[:, :2, :2] = mu[:, None, None] * ((gn / yr)[:, None, None] * (_EYE2 - P)
                                         + (mu_hat * f)[:, None, None] * P)
    dP[:, :2, 2] = (mu * f)[:, None] * t
    dP[:, 2, :2] = (mu_hat * f)[:, None] * t
    dP[:, 2, 2] = f
    g = np.where(slide[:, None], gn[:, None] * dir_, 0.0)
    g[stick] = y[stick]
    dP[~slide] = 0.0
    dP[stick] = _EYE3
    dmuhat = np.where(slide[:, None], dir_ * (f * (yr - mu * gn))[:, None], 0.0)
    return g, dP, dmuhat


class SapImplicitJacobian:
    """The implicit-function Jacobian of one Engine's plant (see the module docstring).

    `columns(x, u, x_next, impulses)` returns ∂x_next/∂[x, u] [B, 42, 57] of a batch, and
    which elements it covers (the caller uses AutoDiffXd for the others).
    """

    def __init__(self, engine):
        e = self.engine = engine
        L = e.layout
        self.nq, self.nv, self.nu = L.nq, L.nv, L.nu
        self.dt = e.dt
        plant = e.plant
        self.damping = e.skeleton.damping_v()
        self.actuation = e.actuation
        # The inverse dynamics do not depend on the pelvis position at all, so AutoDiffXd is
        # seeded on the other 18 q and the 21 v.
        self.nq_seeded = np.setdiff1d(np.arange(L.nq), L.base_xyz_q)
        k = len(self.nq_seeded) + L.nv
        seed = np.zeros((L.nx, k))
        seed[self.nq_seeded, np.arange(len(self.nq_seeded))] = 1.0
        seed[L.nq + np.arange(L.nv), len(self.nq_seeded) + np.arange(L.nv)] = 1.0
        self.seed = seed
        # Gravity as a uniform upward acceleration of the pelvis: ID(q, v, a + a_g) =
        # M a + C v − τ_g, with no force elements evaluated.
        self.a_g = np.zeros(L.nv)
        self.a_g[L.base_v_v[2]] = -float(plant.gravity_field().gravity_vector()[2])
        self.pad, self.cad = e.plant_ad, e.plant_ad_context
        self.forces_ad = MultibodyForces_[AutoDiffXd](self.pad)
        self.tree = TreeDerivatives(plant, BASE_JOINT)
        self.rpy, self.w = L.base_rpy_q, L.base_w_v
        self.sphere_body_array = np.array([self.tree.index[s.body_index] for s in e.foot_spheres])
        self.beta_factor = plant.get_sap_near_rigid_threshold() ** 2 / (4 * math.pi ** 2)
        inspector = e.scene_graph.model_inspector()
        kG = _material(inspector, e.ground_id, "point_contact_stiffness")
        tauG = _material(inspector, e.ground_id, "relaxation_time", 0.0)
        muG = _material(inspector, e.ground_id, "coulomb_friction").dynamic_friction()
        contact = []  # per sphere: (w_S, k, τ, μ)
        for s in e.foot_spheres:
            kS = _material(inspector, s.geometry_id, "point_contact_stiffness")
            tauS = _material(inspector, s.geometry_id, "relaxation_time", 0.0)
            muS = _material(inspector, s.geometry_id, "coulomb_friction").dynamic_friction()
            contact.append((kS / (kS + kG), kS * kG / (kS + kG), tauS + tauG,
                            2 * muS * muG / (muS + muG) if muS + muG > 0 else 0.0))
        self.contact_array = np.array(contact)  # [8, 4]
        limits = []  # (v index, q index, lower, upper) of the 1-dof joints with limits
        for i in range(plant.num_joints()):
            j = plant.get_joint(JointIndex(i))
            if j.num_positions() == 1 and j.num_velocities() == 1:
                lo, hi = j.position_lower_limits()[0], j.position_upper_limits()[0]
                if np.isfinite(lo) or np.isfinite(hi):
                    limits.append((j.velocity_start(), j.position_start(), lo, hi))
        self.limit_arrays = (np.array([l[0] for l in limits], dtype=int),
                             np.array([l[1] for l in limits], dtype=int),
                             np.array([l[2] for l in limits]), np.array([l[3] for l in limits]))
        self.forces = MultibodyForces_[float](plant)  # zero: inverse dynamics without forces
        self.F_u = -self.dt * self.actuation          # ∂F/∂u [21, 15]
        self.eye_q, self.eye_v = np.eye(L.nq), np.eye(L.nv)
        self.no_seed = np.zeros((L.nv, 0))  # vdot carries no derivatives
        # Elements covered / left to AutoDiffXd, and joint-limit impulses met (for tests).
        self.stats = {"implicit": 0, "fallback": 0, "limit_impulses": 0}

    # ------------------------------------------------------------------ AutoDiffXd
    def _autodiff_inverse_dynamics(self, x: np.ndarray, a: np.ndarray, out: np.ndarray):
        """out [21, 42] = ∂ID/∂[q, v] of the inverse dynamics M(q) a + C(q, v) v at x [42] and
        vdot = a [21], by AutoDiffXd (no force elements; the pelvis-position columns are 0)."""
        pad, cad = self.pad, self.cad
        pad.SetPositionsAndVelocities(cad, InitializeAutoDiff(x[:, None], self.seed)[:, 0])
        a_ad = InitializeAutoDiff(a[:, None], self.no_seed)[:, 0]
        G = ExtractGradient(pad.CalcInverseDynamics(cad, a_ad, self.forces_ad))
        nq = len(self.nq_seeded)
        out[:, self.nq_seeded] = G[:, :nq]
        out[:, self.nq:] = G[:, nq:]

    # ------------------------------------------------------------------ Jacobian columns
    def columns(self, x: np.ndarray, u: np.ndarray, x_next: np.ndarray, impulses: list):
        """x [B, 42], u [B, 15], x_next [B, 42] (Drake's double steps of them); impulses[b]:
        sphere index -> impulse on that sphere (N s, world) as Drake reported for element b, or
        None when it reported a contact other than foot-sphere/ground.

        Returns G [B, 42, 57] = ∂x_next/∂[x, u] and ok [B] (False: this module does not model
        the step; the caller must use AutoDiffXd for that element)."""
        plant, ctx, tree = self.engine.plant, self.engine.kin_context, self.tree
        B, nq, nv, dt = x.shape[0], self.nq, self.nv, self.dt
        q, v0, v = x[:, :nq], x[:, nq:], x_next[:, nq:]
        a = (v - v0) / dt
        M = np.empty((B, nv, nv))
        bias = np.empty((B, nv))                   # C(q, v0) v0 − τ_g(q)
        poses = np.empty((B, len(tree.bodies), 3, 4))
        dID = np.zeros((B, nv, nq + nv))
        for b in range(B):
            plant.SetPositionsAndVelocities(ctx, x[b])
            M[b] = plant.CalcMassMatrix(ctx)
            bias[b] = plant.CalcInverseDynamics(ctx, self.a_g, self.forces)
            poses[b] = tree.poses(ctx)
            self._autodiff_inverse_dynamics(x[b], a[b] + self.a_g, dID[b])
        A = M + dt * np.diag(self.damping)[None]
        Adiag = np.diagonal(A, axis1=1, axis2=2)
        # B u + τ_g − C v0 − D v0 (N m, N): the free-motion generalized force of v*.
        tau_free = u @ self.actuation.T - bias - self.damping * v0
        E_rpy, N_rpy, dNv_rpy = rpy_maps(q[:, self.rpy], v[:, self.w])  # q̇ = N v: the RPY block
        tree.update(poses, E_rpy)
        dMd = tree.mass_diagonal_derivative()
        # ∂F/∂q, ∂F/∂v0 and H before the constraints; r: the momentum residual
        # A (v − v*) − Σ Jᵀγ, which must vanish at Drake's v (checked below).
        Fq = dt * dID[:, :, :nq]
        Fv0 = dt * dID[:, :, nq:] - M
        H = A.copy()
        momentum = np.einsum("bij,bj->bi", A, v - v0)
        r = momentum - dt * tau_free
        scale = np.abs(momentum).max(axis=1) + dt * np.abs(tau_free).max(axis=1) + 1e-12
        ok = np.array([imp is not None for imp in impulses])
        elem = np.array([b for b, imp in enumerate(impulses) if imp is not None for _ in imp], dtype=int)
        if elem.size:
            spheres = np.array([s for imp in impulses if imp is not None for s in imp], dtype=int)
            ref = np.array([imp[s] for imp in impulses if imp is not None for s in imp])
            g = self._contacts(elem, spheres, v, Adiag, dMd, Fq, H, r)
            bad = np.abs(g - ref).max(axis=1) > GAMMA_RTOL * np.maximum(1.0, np.abs(ref).max(axis=1))
            ok[elem[bad]] = False
        self._limits(q, v0, v, A, Adiag, tau_free, dMd, Fq, H, r)
        ok &= np.abs(r).max(axis=1) <= RESIDUAL_RTOL * scale  # else a constraint we do not model
        rhs = np.concatenate([Fq, Fv0, np.broadcast_to(self.F_u, (B, nv, self.nu))], axis=2)
        H[~ok] = self.eye_v  # keep the batched solve well posed; those columns are discarded
        dv = -np.linalg.solve(H, rhs)                              # [B, 21, 57]
        # q_next = q + dt N(q) v_next, N the identity but for the RPY block.
        G = np.empty((B, 2 * nq, rhs.shape[2]))
        G[:, nq:] = dv
        G[:, :nq] = dt * dv
        G[:, self.rpy] = dt * (N_rpy @ dv[:, self.w])
        G[:, :nq, :nq] += self.eye_q
        G[:, self.rpy[:, None], self.rpy[None, :]] += dt * dNv_rpy
        self.stats["implicit"] += int(ok.sum())
        self.stats["fallback"] += int((~ok).sum())
        return G, ok

    def _contacts(self, elem, spheres, v, Adiag, dMd, Fq, H, r):
        """The foot-ground friction-cone constraints (contact c: sphere spheres[c] of batch
        element elem[c]) into Fq, H and r [B, ...]; returns the impulses γ [c, 3] (on the
        spheres, world). Contacts are processed together per chain length (one group here:
        both feet hang on 12 coordinates)."""
        g = np.empty((len(elem), 3))
        lengths = self.tree.chain_length[self.sphere_body_array[spheres]]
        for m in np.unique(lengths):
            rows = np.flatnonzero(lengths == m)
            g[rows] = self._contacts_on(elem[rows], spheres[rows], v, Adiag, dMd, Fq, H, r)
        return g

    def _contacts_on(self, elem, spheres, v, Adiag, dMd, Fq, H, r):
        """_contacts for spheres whose bodies have chains of one length m: everything lives on
        each body's chain (a foot: pelvis 6, hip 3, knee, ankle, subtalar), except ∂w/∂q,
        which sees all of q through the pelvis rows of ∂diag(M)/∂q."""
        e, tree, dt = self.engine, self.tree, self.dt
        body = self.sphere_body_array[spheres]
        ch = tree.chains(body)                                      # [c, m]
        ec = elem[:, None]
        wS, k, tau, mu = self.contact_array[spheres].T
        p_S = np.einsum("cij,cj->ci", tree.R[elem, body], e.p_BS[spheres]) + tree.p[elem, body]
        dp_S = tree.point_motion(elem, body, p_S)                  # [c, 3, m]
        scale = np.stack([np.ones_like(wS), np.ones_like(wS), wS], axis=1)
        p_C = p_S * scale
        p_C[:, 2] -= wS * e.radius[spheres]
        J, dJ = tree.contact_jacobians(elem, body, p_C, dp_S * scale[:, :, None])  # [c, 3, m]
        phi, dphi = p_S[:, 2] - e.radius[spheres], dp_S[:, 2]
        Ad = Adiag[ec, ch]
        Y = np.transpose(J, (0, 2, 1)) / Ad[:, :, None]            # diag(A)⁻¹ Jᵀ [c, m, 3]
        W = J @ Y                                                   # [c, 3, 3]
        normW = np.sqrt((W * W).sum(axis=(1, 2)))
        w = normW / 3.0
        rigid, soft = self.beta_factor * w, 1.0 / (dt * k * (dt + tau))
        Rt, Rn = SIGMA * w, np.maximum(rigid, soft)
        R = np.stack([Rt, Rt, Rn], axis=1)
        v_ch = v[ec, ch]
        y = -(J @ v_ch[:, :, None])[..., 0] / R
        y[:, 2] -= phi / (dt + tau) / Rn
        g, dP, dg_dmuhat = project_cones(y, mu, Rt, Rn)
        # ∂w/∂q from W = J diag(A)⁻¹ Jᵀ: ∂W = ∂J Y + Yᵀ ∂Jᵀ − J diag(∂A/A²) Jᵀ.
        WY = W @ np.transpose(Y, (0, 2, 1))                         # [c, 3, m]
        JWJ = (J * (W @ J)).sum(axis=1)                             # (Jᵀ W J)_jj [c, m]
        dw = -((JWJ / Ad ** 2)[:, None, :] @ dMd[ec, ch])[:, 0]     # [c, n]
        rows = np.arange(len(elem))[:, None]
        dw[rows, ch] += 2.0 * dJ.weighted(WY)
        dw /= 3.0 * normW[:, None]
        dR = np.stack([np.full_like(w, SIGMA), np.full_like(w, SIGMA),
                       np.where(rigid > soft, self.beta_factor, 0.0)], axis=1)[:, :, None] * dw[:, None, :]
        dy = -(y / R)[:, :, None] * dR                              # [c, 3, n]
        dych = -dJ.times(v_ch) / R[:, :, None]
        dych[:, 2] -= dphi / ((dt + tau) * Rn)[:, None]
        dy[rows[:, :, None], np.arange(3)[None, :, None], ch[:, None, :]] += dych
        dmuhat = mu[:, None] * (dR[:, 0] / Rn[:, None] - (Rt / Rn ** 2)[:, None] * dR[:, 2])
        dg = dP @ dy + dg_dmuhat[:, :, None] * dmuhat[:, None, :]   # [c, 3, n]
        JT = np.transpose(J, (0, 2, 1))
        dFq = JT @ dg                                               # [c, m, n]
        dFq[rows[:, :, None], np.arange(ch.shape[1])[None, :, None], ch[:, None, :]] += dJ.transposed(g)
        np.subtract.at(Fq, (ec, ch), dFq)
        np.add.at(H, (elem[:, None, None], ch[:, :, None], ch[:, None, :]), JT @ ((dP / R[:, None, :]) @ J))
        np.subtract.at(r, (ec, ch), (JT @ g[:, :, None])[..., 0])
        return g

    def _limits(self, q, v0, v, A, Adiag, tau_free, dMd, Fq, H, r):
        """Drake's joint-limit constraints into Fq, H and r [B, ...]: a limit enters when it
        lies within q ± 2 dt max(|v0|, |v*|) and then pushes with γ = max(y, 0)."""
        dt = self.dt
        iv, iq, lo, hi = self.limit_arrays
        v_star = v0 + dt * np.linalg.solve(A, tau_free[:, :, None])[..., 0]
        reach = LIMIT_WINDOW * dt * np.maximum(np.abs(v0[:, iv]), np.abs(v_star[:, iv]))
        beta_factor = LIMIT_BETA ** 2 / (4 * math.pi ** 2)
        soft = 1.0 / (dt * LIMIT_STIFFNESS * 2.0 * dt)
        for sign, limit, active in ((1.0, lo, lo[None] >= q[:, iq] - reach),
                                    (-1.0, hi, hi[None] <= q[:, iq] + reach)):
            for b, j in zip(*np.nonzero(active)):
                jv, jq = iv[j], iq[j]
                w = 1.0 / Adiag[b, jv]
                rigid = beta_factor * w
                R = max(rigid, soft)
                y = (-sign * (q[b, jq] - limit[j]) / (2.0 * dt) - sign * v[b, jv]) / R
                if y <= 0.0:
                    continue
                self.stats["limit_impulses"] += 1
                # ∂y/∂q through R = β²/(4π²) w, w = 1/A_kk: ∂R/∂q = −β²/(4π²) w² ∂A_kk/∂q.
                dy = (y / R) * beta_factor * w ** 2 * dMd[b, jv] if rigid > soft else np.zeros(self.nq)
                dy[jq] -= sign / (2.0 * dt * R)
                Fq[b, jv] -= sign * dy
                H[b, jv, jv] += 1.0 / R
                r[b, jv] -= sign * y

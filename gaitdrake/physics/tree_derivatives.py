"""Closed-form q-derivatives of a floating tree of revolute joints: point motions, contact
Jacobians and the mass matrix diagonal, in double precision.

The implicit-function Jacobian of a SAP step (gaitdrake.physics.sap_ift) needs ∂J/∂q of each contact
Jacobian and ∂diag(M)/∂q (through SAP's Delassus estimate). AutoDiffXd gives both, but at the
cost of a derivative vector per scalar operation; here they follow from rigid-body motion alone:

Every coordinate q_k moves the bodies of its subtree (all bodies for the floating base) rigidly:
    revolute joint k: a rotation about its world axis â_k through its origin o_k,
    pelvis roll/pitch/yaw: a rotation about the pelvis origin p_P with ω = E(rpy)[:, k]
        (E = N⁻¹, the RPY joint's map from rpy rates to world angular velocity),
    pelvis x/y/z: a translation along the world axis,
so a point p on a moved body has ∂p/∂q_k = a_k × (p − o_k) (or t_k), and an axis u has
∂u/∂q_k = a_k × u. A velocity coordinate d of the same tree acts on a point of its subtree
through the column u_d × (p − o_d) (rotation; pelvis angular velocity uses the fixed world
axes about p_P) or u_d (translation). Differentiating these columns gives ∂J/∂q, and
M_dd = Σ_b∈sub(d) [u_dᵀ X_b u_d + m_b ‖u_d × (c_b − o_d)‖²] (X_b the body's rotational inertia
about its centre of mass c_b, world) gives ∂M_dd/∂q; M_dd is unchanged by any motion that
carries the axis of d with its subtree.

Checked against Drake's AutoDiffXd (tests/test_sap_ift.py).
"""
from __future__ import annotations

import numpy as np
from pydrake.multibody.tree import BodyIndex, JointIndex


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b over the last axis, broadcast (np.cross's axis handling dominates on these small
    arrays)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def rpy_maps(rpy: np.ndarray, w: np.ndarray):
    """Drake's RpyFloatingJoint kinematics, R = Rz(yaw) Ry(pitch) Rx(roll) and world angular
    velocity ω, for rpy, w [..., 3], in closed form (det E = cos pitch). Returns
    E [..., 3, 3] (ω = E rpy rates), N = E⁻¹ [..., 3, 3] (rpy rates = N ω) and ∂(N ω)/∂rpy
    [..., 3, 3] at fixed ω."""
    p, y = rpy[..., 1], rpy[..., 2]
    sp, cp, sy, cy = np.sin(p), np.cos(p), np.sin(y), np.cos(y)
    tp = sp / cp
    E = np.zeros(rpy.shape[:-1] + (3, 3))
    E[..., 0, 0], E[..., 0, 1] = cp * cy, -sy
    E[..., 1, 0], E[..., 1, 1] = cp * sy, cy
    E[..., 2, 0], E[..., 2, 2] = -sp, 1.0
    N = np.zeros(rpy.shape[:-1] + (3, 3))
    N[..., 0, 0], N[..., 0, 1] = cy / cp, sy / cp
    N[..., 1, 0], N[..., 1, 1] = -sy, cy
    N[..., 2, 0], N[..., 2, 1], N[..., 2, 2] = cy * tp, sy * tp, 1.0
    # N ω = (c / cp, s, tp c + ω_z), c = cy ω_x + sy ω_y and s = −sy ω_x + cy ω_y = ∂c/∂yaw.
    c = cy * w[..., 0] + sy * w[..., 1]
    s = -sy * w[..., 0] + cy * w[..., 1]
    dNw = np.zeros(rpy.shape[:-1] + (3, 3))  # roll: no dependence
    dNw[..., 0, 1], dNw[..., 0, 2] = c * tp / cp, s / cp
    dNw[..., 1, 2] = -c
    dNw[..., 2, 1], dNw[..., 2, 2] = c / cp ** 2, tp * s
    return E, N, dNw


class TreeDerivatives:
    """Derivative machinery for a finalized double MultibodyPlant whose only joints are one
    RpyFloatingJoint (v = [ω_W, v_WP]) and 1-dof revolute joints.

    update(poses, N_rpy) sets the configurations of a batch; the other methods use them."""

    def __init__(self, plant, base_joint_name: str):
        self.plant = plant
        nq, nv = plant.num_positions(), plant.num_velocities()
        if nq != nv:
            raise ValueError("TreeDerivatives needs as many positions as velocities")
        self.n = nv
        self.bodies = [plant.get_body(BodyIndex(i)) for i in range(1, plant.num_bodies())]
        self.index = {b.index(): i for i, b in enumerate(self.bodies)}
        parent = self._read_joints(base_joint_name)
        self._motion_masks(parent)
        si = [b.CalcSpatialInertiaInBodyFrame(plant.CreateDefaultContext()) for b in self.bodies]
        self.mass = np.array([s.get_mass() for s in si])
        self.com_B = np.array([s.get_com() for s in si])
        self.I_com_B = np.array([s.Shift(s.get_com()).CalcRotationalInertia().CopyToFullMatrix3()
                                 for s in si])
        self._per_call_constants()

    def _read_joints(self, base_joint_name: str) -> dict[int, int]:
        """self.pelvis and self.revolute, (q index, v index, child body i, X_BM of its child
        frame, axis_M) per revolute joint; returns each child body's parent body (indices
        into self.bodies)."""
        plant, index = self.plant, self.index
        base = plant.GetJointByName(base_joint_name)
        if base.position_start() != 0 or base.velocity_start() != 0:
            raise ValueError("the floating base must come first in q and v")
        self.pelvis = index[base.child_body().index()]
        parent, self.revolute = {}, []
        for j in (plant.get_joint(JointIndex(i)) for i in range(plant.num_joints())):
            if j.index() == base.index():
                continue
            if j.num_velocities() != 1 or not hasattr(j, "revolute_axis"):
                raise ValueError(f"joint {j.name()!r}: only revolute joints are supported")
            c = index[j.child_body().index()]
            parent[c] = index[j.parent_body().index()]
            self.revolute.append((j.position_start(), j.velocity_start(), c,
                                  j.frame_on_child().GetFixedPoseInBodyFrame(),
                                  np.asarray(j.revolute_axis(), dtype=float)))
        return parent

    def _motion_masks(self, parent: dict[int, int]) -> None:
        """Which coordinate moves which body, axis and point (self.moved, axis_moves,
        point_moves, is_rot_v) and the nonzero pattern of ∂M_dd/∂q_k (self.mass_pairs)."""
        nv, nb = self.n, len(self.bodies)
        # moved[k, b]: coordinate k (q or v, same index) moves body b.
        moved = np.zeros((nv, nb), dtype=bool)
        moved[:6] = True
        children = {i: [c for c, p in parent.items() if p == i] for i in range(nb)}

        def subtree(i):
            out, stack = [], [i]
            while stack:
                s = stack.pop()
                out.append(s)
                stack.extend(children[s])
            return out

        parent_of_dof = np.full(nv, -1)
        for _, iv, c, _, _ in self.revolute:
            moved[iv, subtree(c)] = True
            parent_of_dof[iv] = parent[c]
        self.moved = moved
        # axis_moves[k, d]: q_k carries the axis (and origin) of revolute dof d with it.
        self.axis_moves = np.zeros((nv, nv), dtype=bool)
        for _, iv, _, _, _ in self.revolute:
            self.axis_moves[:, iv] = moved[:, parent_of_dof[iv]]
        self.is_rot_v = np.ones(nv, dtype=bool)
        self.is_rot_v[3:6] = False
        # ∂M_dd/∂q_k is nonzero only for rotations k that do not carry d's axis, d rotational.
        own_axis = np.eye(nv, dtype=bool)
        own_axis[0:3, 0:3] = False  # the pelvis turns about E's columns, not its world axes
        # ... and that move only bodies of d's subtree (else nothing of M_dd moves at all).
        inside = np.all(moved[None, :, :] <= moved[:, None, :], axis=2)  # [d, k]
        self.mass_pairs = (self.is_rot_v[:, None] & self.is_rot_v[None, :]
                           & ~self.axis_moves.T & ~own_axis & inside)
        # point_moves[k, d]: q_k moves the origin o_d of dof d (the pelvis origin for the base).
        self.point_moves = self.axis_moves.copy()
        self.point_moves[3:6, 0:3] = True

    def _per_call_constants(self) -> None:
        """Constants of update, chains, contact_jacobians and mass_diagonal_derivative."""
        nv, moved, nb = self.n, self.moved, len(self.bodies)
        self._base_u = np.concatenate([np.eye(3), np.eye(3)])
        self._trans_dir = np.zeros((nv, 3))  # the direction of each translational coordinate
        self._trans_dir[3:6] = np.eye(3)
        chains = [np.flatnonzero(moved[:, b]) for b in range(nb)]
        self.chain_length = np.array([len(c) for c in chains])  # [nb]
        self._chain_table = np.zeros((nb, self.chain_length.max()), dtype=int)
        for b, c in enumerate(chains):
            self._chain_table[b, :len(c)] = c
        self._rev_v = np.array([iv for _, iv, _, _, _ in self.revolute])
        self._rev_child = np.array([c for _, _, c, _, _ in self.revolute])
        self._rev_axis_B = np.array([X.rotation().matrix() @ ax for _, _, _, X, ax in self.revolute])
        self._rev_p_B = np.array([X.translation() for _, _, _, X, _ in self.revolute])
        # q_k turns the axis of d (k rotational and carrying d's axis); which bodies each
        # coordinate moves, and the mass it moves.
        self._axis_turns = self.axis_moves & self.is_rot_v[:, None]
        self._moved_f = moved.astype(float)
        self._subtree_mass = self._moved_f @ self.mass

    # ------------------------------------------------------------------ per q
    def poses(self, context) -> np.ndarray:
        """[nb, 3, 4] world poses [R | p] of the bodies at context's q (Drake's kinematics)."""
        return np.array([self.plant.EvalBodyPoseInWorld(context, b).GetAsMatrix34()
                         for b in self.bodies])

    def update(self, X: np.ndarray, E_rpy: np.ndarray):
        """Set the configurations of a batch: X [B, nb, 3, 4] body poses (self.poses), E_rpy
        [B, 3, 3] the RPY joint's map from rpy rates to world angular velocity
        (rpy_maps)."""
        B, n = X.shape[0], self.n
        self.R, self.p = X[..., :3], X[..., 3]                 # [B, nb, 3, 3], [B, nb, 3]
        u = np.empty((B, n, 3))  # velocity coordinates: axis (rotation) or direction (translation)
        o = np.empty((B, n, 3))  # ... and the point the rotation is about
        u[:, 0:6] = self._base_u
        o[:, 0:6] = self.p[:, self.pelvis, None]
        Rc = self.R[:, self._rev_child]
        u[:, self._rev_v] = np.einsum("bjik,jk->bji", Rc, self._rev_axis_B)
        o[:, self._rev_v] = np.einsum("bjik,jk->bji", Rc, self._rev_p_B) + self.p[:, self._rev_child]
        a = u.copy()             # q coordinates: the same, but rpy rates turn about E's columns
        a[:, 0:3] = np.transpose(E_rpy, (0, 2, 1))
        self.u, self.o, self.a = u, o, a
        self.c = np.einsum("bnij,nj->bni", self.R, self.com_B) + self.p  # centres of mass
        self.X = self.R @ self.I_com_B[None] @ np.transpose(self.R, (0, 1, 3, 2))

    def chain(self, body: int) -> np.ndarray:
        """The coordinates (q and v alike) that move body `body`, in order: every other
        coordinate leaves its points, and their Jacobian columns, alone."""
        return self._chain_table[body, :self.chain_length[body]]

    def chains(self, bodies: np.ndarray) -> np.ndarray:
        """[c, m] the chains of bodies [c], which must all have the same length m."""
        m = self.chain_length[bodies]
        if m.size == 0 or np.any(m != m[0]):
            raise ValueError("chains of different lengths: group the bodies by chain length")
        return self._chain_table[bodies, :m[0]]

    def point_motion(self, elem: np.ndarray, bodies: np.ndarray, p: np.ndarray) -> np.ndarray:
        """∂p/∂q_chain [c, 3, m] of points p [c, 3] (world) fixed on bodies[c] in batch
        elements elem [c], over each body's chain (self.chains(bodies))."""
        ch, e = self.chains(bodies), elem[:, None]
        d = cross(self.a[e, ch], p[:, None, :] - self.o[e, ch])  # [c, m, 3]
        trans = ~self.is_rot_v[ch]
        d[trans] = self._trans_dir[ch[trans]]
        return np.transpose(d, (0, 2, 1))

    def contact_jacobians(self, elem: np.ndarray, bodies: np.ndarray, p: np.ndarray,
                          dp: np.ndarray):
        """J [c, 3, m] = ∂v_Bc/∂v_chain of the points Bc of bodies[c] at p [c, 3] (world) in
        batch elements elem [c], and ∂J/∂q_chain as a JacobianDerivative, for points that
        themselves move as dp = ∂p/∂q_chain [c, 3, m] (a contact point is not fixed on its
        body). Columns and derivatives outside a body's chain are zero."""
        ch, e = self.chains(bodies), elem[:, None]
        rot = self.is_rot_v[ch]
        u = self.u[e, ch]
        r = p[:, None, :] - self.o[e, ch]                  # [c, m, 3]
        J = cross(u, r)
        J[~rot] = self._trans_dir[ch[~rot]]
        # ∂u_d/∂q_k and u_d × ∂o_d/∂q_k [k, d, 3] once per (element, body) with contacts.
        keys = elem * len(self.bodies) + bodies
        _, first, inv = np.unique(keys, return_index=True, return_inverse=True)
        pe, pc = elem[first][:, None], ch[first]
        a, up, o = self.a[pe, pc], self.u[pe, pc], self.o[pe, pc]          # [P, m, 3]
        k, d = pc[:, :, None], pc[:, None, :]
        du = cross(a[:, :, None, :], up[:, None, :, :])
        du *= self._axis_turns[k, d][..., None]
        do = cross(a[:, :, None, :], o[:, None, :, :] - o[:, :, None, :])
        trans = ~self.is_rot_v[pc]                                         # [P, m]
        do[trans] = self._trans_dir[pc[trans]][:, None, :]
        do *= self.point_moves[k, d][..., None]
        u_do = cross(up[:, None, :, :], do)
        return np.transpose(J, (0, 2, 1)), JacobianDerivative(
            du[inv], u_do[inv], u, r, np.transpose(dp, (0, 2, 1)), rot)

    def mass_diagonal_derivative(self) -> np.ndarray:
        """∂M_dd/∂q_k [B, n (d), n (k)].

        Only rotations k that do not carry d's axis count (self.mass_pairs), and for those the
        bodies k moves all lie in d's subtree; so the sum over bodies reduces to moments of k's
        subtree: mass m, first moment h = Σ m_b c_b, second moment K = Σ m_b c_b c_bᵀ and
        rotational inertia Xc = Σ X_b. With κ = u_d × a_k, σ = a_k × o_k:
            ∂M_dd/∂q_k = 2 [κ·(Xc u_d) + Σ_b m_b (r·s − (u_d·r)(u_d·s))],
        r = c_b − o_d, s = a_k × (c_b − o_k) = a_k × c_b − σ, summed in closed form."""
        u, a, o, c = self.u, self.a, self.o, self.c
        B, n, nb = u.shape[0], self.n, len(self.mass)
        W, m = self._moved_f, self._subtree_mass                   # [k, b], [k]
        mc = self.mass[None, :, None] * c                          # [B, b, 3]
        h = W @ mc                                                 # [B, k, 3]
        K = (W @ (mc[..., :, None] * c[..., None, :]).reshape(B, nb, 9)).reshape(B, n, 3, 3)
        Xc = (W @ self.X.reshape(B, nb, 9)).reshape(B, n, 3, 3)
        kappa = cross(u[:, :, None, :], a[:, None, :, :])          # [B, d, k, 3]
        sigma = cross(a, o)                                        # [B, k, 3]
        Xu = (u @ np.transpose(Xc.reshape(B, n * 3, 3), (0, 2, 1))).reshape(B, n, n, 3)
        t1 = (kappa * Xu).sum(axis=3)
        alpha = (u * o).sum(axis=2)                                # [B, d] u_d·o_d
        beta = u @ np.transpose(sigma, (0, 2, 1))                  # [B, d, k] u_d·σ_k
        rs = (-(h * sigma).sum(axis=2)[:, None, :] - o @ np.transpose(cross(a, h), (0, 2, 1))
              + m[None, None, :] * (o @ np.transpose(sigma, (0, 2, 1))))
        uK = (u @ np.transpose(K, (0, 2, 1, 3)).reshape(B, 3, n * 3)).reshape(B, n, n, 3)
        us = ((uK * kappa).sum(axis=3) - beta * (u @ np.transpose(h, (0, 2, 1)))
              - alpha[:, :, None] * (kappa * h[:, None]).sum(axis=3)
              + m[None, None, :] * alpha[:, :, None] * beta)
        return 2.0 * (t1 + rs - us) * self.mass_pairs[None]


class JacobianDerivative:
    """∂J/∂q of c point Jacobians, ∂J[c, :, d]/∂q_k = on[c, d] (∂u_d × r_cd + u_d × ∂p_c − u_d × ∂o_d),
    kept in factors: the three products the implicit Jacobian needs are contracted directly,
    cheaper than forming the [c, 3, m, m] tensor. Arrays (d, k over one body's chain of m
    coordinates): du, u_do [c, k, d, 3], u, r [c, d, 3], dpT [c, k, 3], on [c, d]."""

    def __init__(self, du, u_do, u, r, dpT, on):
        self.du, self.u_do, self.u, self.r, self.dpT, self.on = du, u_do, u, r, dpT, on

    def dense(self) -> np.ndarray:
        """The full ∂J/∂q [c, 3, n (d), n (k)] (for tests)."""
        dJ = (cross(self.du, self.r[:, None]) + cross(self.u[:, None], self.dpT[:, :, None])
              - self.u_do)
        dJ *= self.on[:, None, :, None]
        return np.transpose(dJ, (0, 3, 2, 1))

    def times(self, x: np.ndarray) -> np.ndarray:
        """Σ_d ∂J[c, :, d]/∂q x[c, d] [c, 3, n (k)] for x [c, n] (∂(J v)/∂q at fixed v)."""
        xo = self.on * x                                           # [c, d]
        xr = xo[:, :, None] * self.r                               # [c, d, 3]
        du = self.du
        # Σ_d du × xr, one component at a time as batched matrix-vector products.
        t1 = np.stack([du[..., 1] @ xr[:, :, 2, None] - du[..., 2] @ xr[:, :, 1, None],
                       du[..., 2] @ xr[:, :, 0, None] - du[..., 0] @ xr[:, :, 2, None],
                       du[..., 0] @ xr[:, :, 1, None] - du[..., 1] @ xr[:, :, 0, None]],
                      axis=1)[..., 0]                              # [c, 3, k]
        w = (xo[:, :, None] * self.u).sum(axis=1)                  # [c, 3]
        t2 = cross(w[:, None, :], self.dpT)                        # [c, k, 3]
        t3 = (self.u_do * xo[:, None, :, None]).sum(axis=2)        # [c, k, 3]
        return t1 + np.transpose(t2 - t3, (0, 2, 1))

    def weighted(self, Y: np.ndarray) -> np.ndarray:
        """Σ_{i, d} Y[c, i, d] ∂J[c, i, d]/∂q_k [c, n (k)] for Y [c, 3, n]."""
        Yo = np.transpose(Y, (0, 2, 1)) * self.on[:, :, None]      # [c, d, 3]
        c, n = Yo.shape[:2]
        z = cross(self.r, Yo)                                      # Y·(du × r) = du·(r × Y)
        zeta = cross(Yo, self.u).sum(axis=1)                       # Σ_d Y_d × u_d [c, 3]
        k = self.du.shape[1]
        return ((self.du.reshape(c, k, n * 3) @ z.reshape(c, n * 3, 1))[..., 0]
                + (self.dpT @ zeta[:, :, None])[..., 0]
                - (self.u_do.reshape(c, k, n * 3) @ Yo.reshape(c, n * 3, 1))[..., 0])

    def transposed(self, g: np.ndarray) -> np.ndarray:
        """Σ_i g[c, i] ∂J[c, i, d]/∂q_k [c, n (d), n (k)] for g [c, 3] (∂(Jᵀγ)/∂q at fixed γ,
        per point)."""
        on = self.on.astype(float)
        rho = on[:, :, None] * cross(self.r, g[:, None, :])        # [c, d, 3]
        pi = cross(self.dpT, g[:, None, :])                        # [c, k, 3] ∂p × g
        t1 = (self.du * rho[:, None]).sum(axis=3)                  # [c, k, d]
        t2 = on[:, :, None] * (self.u @ np.transpose(pi, (0, 2, 1)))  # [c, d, k]
        t3 = (self.u_do * g[:, None, None, :]).sum(axis=3) * on[:, None, :]  # [c, k, d]
        return np.transpose(t1 - t3, (0, 2, 1)) + t2

"""The Drake side of the physics bridge: a per-process `Engine` (one subject's plant, its
double and AutoDiffXd diagrams and contexts) that steps batches and computes their Jacobians.

This module does not import torch: worker processes (gaitdrake.physics.pool) load only Drake.
An `Engine` owns the double diagram of the skeleton (gaitdrake.body.skeleton.build_diagram:
plant + scene graph, actuation as input port 0), its AutoDiffXd copy and their contexts, built
once and reused; every batch element is computed by the same code whatever the batch, so
results are bit-identical for any split over worker processes.

Divergence bounds (all checked on every next state; finiteness and the speed bounds also on the
input state x, finiteness on the torques u):
    MAX_PENETRATION_M        0.05 m   any foot sphere deeper than this below the ground
    MAX_JOINT_RATE_RAD_S     50 rad/s any joint rate (fastest human joint motions, e.g. knee
                                      extension in sprinting or kicking, stay below ~30 rad/s)
    MAX_PELVIS_SPEED_M_S     20 m/s   pelvis linear speed (sprinting peaks at ~12 m/s)
    MAX_PELVIS_RATE_RAD_S    50 rad/s pelvis angular speed
A violation raises DivergenceError("step t, batch element b: <what>"); so does an exception
thrown by Drake's SAP solver for that element.
"""
from __future__ import annotations

import gc

import numpy as np
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.common import Parallelism
from pydrake.systems.analysis import BatchEvalUniquePeriodicDiscreteUpdate

from gaitdrake.body.skeleton import GRAVITY, MarkerKinematics, Subject, load
from gaitdrake.errors import DivergenceError
from gaitdrake.physics.sap_ift import SapImplicitJacobian

MAX_PENETRATION_M = 0.05
MAX_JOINT_RATE_RAD_S = 50.0
MAX_PELVIS_SPEED_M_S = 20.0
MAX_PELVIS_RATE_RAD_S = 50.0
SEEDINGS = ("implicit", "full")


class Engine:
    """One process's Drake plant and contexts for a subject; not thread-safe.

    subject, dt (s): the body and time step; gravity_m_s2: magnitude of gravity along −z
    (m/s²). seeding: how the exact Jacobian is obtained:
        "implicit" (default) the double step, then the implicit function theorem on SAP's
                   optimality conditions (gaitdrake.physics.sap_ift); AutoDiffXd ("full") for
                   the elements it does not model.
        "full"     Drake's AutoDiffXd step seeded on all 42 + 15 inputs: the reference the
                   implicit Jacobian is tested and benchmarked against.
    """

    def __init__(self, subject: Subject = Subject(), dt: float = 0.005,
                 gravity_m_s2: float = GRAVITY, seeding: str = "implicit"):
        if seeding not in SEEDINGS:
            raise ValueError(f"seeding must be one of {SEEDINGS}, not {seeding!r}")
        # Geometry ids are unique per scene graph: the spheres are those of this plant.
        self.skeleton = sk = load(subject, dt, gravity_m_s2)
        self.diagram, self.plant, self.scene_graph = sk.diagram, sk.plant, sk.scene_graph
        self.foot_spheres, self.layout = sk.foot_spheres, sk.layout
        self.dt = dt
        self.seeding = seeding
        self.context = self.diagram.CreateDefaultContext()
        self.plant_context = self.plant.GetMyContextFromRoot(self.context)
        self.port = self.diagram.get_input_port(0)
        self.kin_context = self.plant.CreateDefaultContext()
        self._mk = MarkerKinematics(sk)
        self.diagram_ad = self.diagram.ToAutoDiffXd()
        self.context_ad = self.diagram_ad.CreateDefaultContext()
        self.port.FixValue(self.context, np.zeros(self.layout.nu))
        self._setup_contacts()
        self._setup_autodiff()
        self.implicit = SapImplicitJacobian(self) if seeding == "implicit" else None

    # ----------------------------------------------------------------- set-up
    def _setup_contacts(self):
        spheres, plant = self.foot_spheres, self.plant
        self.sphere_of_geometry = {s.geometry_id: i for i, s in enumerate(spheres)}
        (self.ground_id,) = plant.GetCollisionGeometriesForBody(plant.world_body())
        self.p_BS = np.array([s.p_BS for s in spheres])  # [8, 3] m
        indices = [s.body_index for s in spheres]
        self.spheres_of_body = [(plant.get_body(i), [k for k, j in enumerate(indices) if j == i])
                                for i in dict.fromkeys(indices)]
        self.radius = np.array([s.radius for s in spheres])  # [8] m
        L = self.layout
        self.joint_v = L.joint_v
        self.base_w_v, self.base_v_v = L.base_w_v, L.base_v_v

    def _setup_autodiff(self):
        L = self.layout
        self.seed_matrix = np.eye(L.nx + L.nu)  # [57, 57]: every input seeded
        self.actuation = self.plant.MakeActuationMatrix()  # [21, 15] B: τ = B u
        for system in self.diagram_ad.GetSystems():
            if system.get_name() == self.plant.get_name():
                self.plant_ad = system
        self.plant_ad_context = self.plant_ad.CreateDefaultContext()

    # ----------------------------------------------------------------- checks
    def check_inputs(self, x: np.ndarray, u: np.ndarray, t: int, offset: int):
        """x [B, 42], u [B, 15]: raise DivergenceError on the first element that is non-finite
        or moves faster than the bounds (penetration is checked on next states only)."""
        for name, a in (("state x", x), ("torque u", u)):
            bad = ~np.isfinite(a)
            if bad.any():
                b, i = np.argwhere(bad)[0]
                raise DivergenceError(f"step {t}, batch element {b + offset}: non-finite {name}"
                                      f"[{i}] = {a[b, i]}")
        for b in range(x.shape[0]):
            self._check_speeds(x[b], f"step {t}, batch element {b + offset}", "state")

    def sphere_centres(self, q: np.ndarray) -> np.ndarray:
        """q [21] -> p_WS [8, 3] foot-sphere centres (m)."""
        plant, ctx = self.plant, self.kin_context
        plant.SetPositions(ctx, q)
        out = np.empty_like(self.p_BS)
        for body, rows in self.spheres_of_body:
            X_WB = plant.EvalBodyPoseInWorld(ctx, body)
            out[rows] = self.p_BS[rows] @ X_WB.rotation().matrix().T + X_WB.translation()
        return out

    def _check_speeds(self, x: np.ndarray, where: str, what: str):
        L = self.layout
        v = x[L.nq:]
        rates = np.abs(v[self.joint_v])
        if rates.max() > MAX_JOINT_RATE_RAD_S:
            j = int(rates.argmax())
            raise DivergenceError(f"{where}: {what} joint rate {L.v_names[self.joint_v[j]]} = "
                                  f"{v[self.joint_v[j]]:.1f} rad/s exceeds {MAX_JOINT_RATE_RAD_S:g}")
        speed = float(np.linalg.norm(v[self.base_v_v]))
        if speed > MAX_PELVIS_SPEED_M_S:
            raise DivergenceError(f"{where}: {what} pelvis speed {speed:.1f} m/s exceeds "
                                  f"{MAX_PELVIS_SPEED_M_S:g}")
        spin = float(np.linalg.norm(v[self.base_w_v]))
        if spin > MAX_PELVIS_RATE_RAD_S:
            raise DivergenceError(f"{where}: {what} pelvis angular speed {spin:.1f} rad/s exceeds "
                                  f"{MAX_PELVIS_RATE_RAD_S:g}")

    def check_next(self, x_next: np.ndarray, t: int, b: int):
        """x_next [42] of element b after step t: raise DivergenceError outside the bounds."""
        L = self.layout
        where = f"step {t}, batch element {b}"
        if not np.all(np.isfinite(x_next)):
            i = int(np.flatnonzero(~np.isfinite(x_next))[0])
            name = L.q_names[i] if i < L.nq else L.v_names[i - L.nq]
            raise DivergenceError(f"{where}: non-finite next state x[{i}] ({name})")
        self._check_speeds(x_next, where, "next state")
        depth = self.radius - self.sphere_centres(x_next[:L.nq])[:, 2]
        if depth.max() > MAX_PENETRATION_M:
            s = int(depth.argmax())
            raise DivergenceError(f"{where}: foot sphere {self.foot_spheres[s].name} "
                                  f"penetrates the ground by {depth[s] * 100:.1f} cm "
                                  f"(> {MAX_PENETRATION_M * 100:g} cm)")

    # ----------------------------------------------------------------- double path
    def _double_update(self, x: np.ndarray, u: np.ndarray, t: int, b: int) -> np.ndarray:
        self.context.SetDiscreteState(x)
        self.port.FixValue(self.context, u)
        try:
            return self.diagram.EvalUniquePeriodicDiscreteUpdate(self.context).get_vector().value().copy()
        except RuntimeError as e:
            raise DivergenceError(f"step {t}, batch element {b}: Drake step failed ({e})") from None

    def contacts(self):
        """Contact results of the step last evaluated: force [8, 3] (N, on each sphere from the
        ground, world), point [8, 3] (m, NaN when not touching the ground) and whether every
        contact was a sphere on the ground. A contact between the two feet is no ground
        reaction and is left out of force and point."""
        force = np.zeros((len(self.radius), 3))
        point = np.full((len(self.radius), 3), np.nan)
        results = self.plant.get_contact_results_output_port().Eval(self.plant_context)
        ground_only = True
        for i in range(results.num_point_pair_contacts()):
            info = results.point_pair_contact_info(i)
            pair = info.point_pair()
            # contact_force() acts on body B; the sphere may be either geometry of the pair.
            if pair.id_A == self.ground_id:
                s, sign = self.sphere_of_geometry[pair.id_B], 1.0
            elif pair.id_B == self.ground_id:
                s, sign = self.sphere_of_geometry[pair.id_A], -1.0
            else:
                ground_only = False
                continue
            force[s] += sign * info.contact_force()
            point[s] = info.contact_point()
        return force, point, ground_only

    def step(self, x: np.ndarray, u: np.ndarray, t: int = 0, contacts: bool = False,
             offset: int = 0):
        """x [B, 42], u [B, 15] -> x_next [B, 42] (+ force [B, 8, 3] N, point [B, 8, 3] m).

        offset: index of x[0] in the caller's whole batch (for error messages)."""
        if contacts:
            return self.forward(x, u, t, offset)[:3]
        self.check_inputs(x, u, t, offset)
        out = np.empty_like(x)
        for b in range(x.shape[0]):
            out[b] = self._double_update(x[b], u[b], t, b + offset)
            self.check_next(out[b], t, b + offset)
        return out

    def simulate(self, x0: np.ndarray, u: np.ndarray, offset: int = 0):
        """x0 [B, 42], u [B, T, 15] -> x [B, T+1, 42], force/point [B, T, 8, 3], markers
        [B, T+1, 20, 3] (m)."""
        B, T = u.shape[:2]
        xs = np.empty((B, T + 1, x0.shape[1]))
        xs[:, 0] = x0
        force = np.zeros((B, T, len(self.radius), 3))
        point = np.full((B, T, len(self.radius), 3), np.nan)
        for t in range(T):
            xs[:, t + 1], force[:, t], point[:, t] = self.step(xs[:, t], u[:, t], t, True, offset)
        nq = self.layout.nq
        markers = np.array([[self._mk.positions(xs[b, k, :nq]) for k in range(T + 1)]
                            for b in range(B)])
        return xs, force, point, markers

    # ----------------------------------------------------------------- Jacobians
    def jacobians(self, x: np.ndarray, u: np.ndarray, t: int = 0, contacts: bool = False,
                  offset: int = 0):
        """x [B, 42], u [B, 15] -> x_next [B, 42], A = ∂x_next/∂x [B, 42, 42],
        Bu = ∂x_next/∂u [B, 42, 15] (+ contact force/point [B, 8, 3] when `contacts`)."""
        L = self.layout
        force = point = None
        if self.implicit is not None:
            x_next, force, point, ground_only = self.forward(x, u, t, offset)
            J = self.implicit_jacobians(x, u, x_next, force, point, ground_only, t, offset)
        else:
            self.check_inputs(x, u, t, offset)
            x_next, J = self._autodiff_jacobians(x, u, t, offset)
            for b in range(x.shape[0]):
                self.check_next(x_next[b], t, b + offset)
        out = (x_next, J[:, :, :L.nx].copy(), J[:, :, L.nx:].copy())
        if contacts:
            if force is None:
                _, force, point = self.step(x, u, t, True, offset)
            out = out + (force, point)
        return out

    def forward(self, x: np.ndarray, u: np.ndarray, t: int = 0, offset: int = 0):
        """The double steps with their contacts (`step` with contacts; what the implicit
        Jacobian starts from): x [B, 42], u [B, 15] ->
        x_next [B, 42], force [B, 8, 3] (N), point [B, 8, 3] (m, NaN off the ground) and
        ground_only [B] (bool: every contact of the element was a foot sphere on the ground).
        Raises DivergenceError like `step`."""
        self.check_inputs(x, u, t, offset)
        B = x.shape[0]
        x_next = np.empty_like(x)
        force = np.zeros((B, len(self.radius), 3))
        point = np.full((B, len(self.radius), 3), np.nan)
        ground_only = np.empty(B, dtype=bool)
        for b in range(B):
            x_next[b] = self._double_update(x[b], u[b], t, b + offset)
            force[b], point[b], ground_only[b] = self.contacts()
            self.check_next(x_next[b], t, b + offset)
        return x_next, force, point, ground_only

    def implicit_jacobians(self, x: np.ndarray, u: np.ndarray, x_next: np.ndarray,
                           force: np.ndarray, point: np.ndarray, ground_only: np.ndarray,
                           t=0, offset=0) -> np.ndarray:
        """∂x_next/∂[x, u] [B, 42, 57] of steps that `forward` took (x, u, and its x_next,
        force, point, ground_only), by the implicit function theorem (gaitdrake.physics.sap_ift);
        elements it does not model go to AutoDiffXd, one by one. Needs seeding "implicit".
        t: the step, offset: the first element's batch index (for error messages); or [B]
        arrays, each element's own step and batch index (gaitdrake.physics.pipeline batches several
        steps)."""
        if self.implicit is None:
            raise ValueError(f"implicit_jacobians needs seeding 'implicit', not {self.seeding!r}")
        B = x.shape[0]
        touching = ~np.isnan(point[:, :, 0])
        impulses = [{s: force[b, s] * self.dt for s in np.flatnonzero(touching[b])}
                    if ground_only[b] else None for b in range(B)]
        gc_was_enabled = gc.isenabled()
        gc.disable()  # as in _autodiff_jacobians: the AutoDiffXd objects form no cycles
        try:
            G, ok = self.implicit.columns(x, u, x_next, impulses)
        finally:
            if gc_was_enabled:
                gc.enable()
        todo = np.flatnonzero(~ok)
        if todo.size:
            steps = np.broadcast_to(t, (B,))
            where = offset + np.arange(B) if np.ndim(offset) == 0 else offset
            for b in todo:
                _, G[b:b + 1] = self._autodiff_jacobians(x[b:b + 1], u[b:b + 1], int(steps[b]),
                                                       int(where[b]))
        return G

    def _autodiff_jacobians(self, x, u, t, offset):
        """x [B, 42], u [B, 15] -> x_next [B, 42], ∂x_next/∂[x, u] [B, 42, 57] from one
        fully seeded AutoDiffXd batch (Drake's BatchEvalUniquePeriodicDiscreteUpdate)."""
        L = self.layout
        B = x.shape[0]
        z = np.concatenate([x, u], axis=1)
        x_next = np.empty_like(x)
        G = np.empty((B, L.nx, z.shape[1]))
        # Thousands of short-lived AutoDiffXd objects would trigger full garbage collections,
        # costly in a process holding torch's many objects; none of them forms a cycle.
        gc_was_enabled = gc.isenabled()
        gc.disable()
        try:
            z_ad = np.empty((z.shape[1], B), dtype=object)
            for b in range(B):
                z_ad[:, b] = InitializeAutoDiff(z[b][:, None], self.seed_matrix)[:, 0]
            try:
                r = BatchEvalUniquePeriodicDiscreteUpdate(
                    self.diagram_ad, self.context_ad, np.zeros((1, B)),
                    np.asfortranarray(z_ad[:L.nx]), np.asfortranarray(z_ad[L.nx:]),
                    parallelize=Parallelism(1))
            except RuntimeError as e:
                # Batch evaluation does not say which element failed: the double path may.
                self.step(x, u, t, False, offset)
                raise DivergenceError(f"step {t}, batch elements {offset}..{offset + B - 1}: "
                                      f"AutoDiffXd step failed ({e})") from None
            for b in range(B):
                x_next[b] = ExtractValue(r[:, b])[:, 0]
                G[b] = ExtractGradient(r[:, b])
            del z_ad, r
        finally:
            if gc_was_enabled:
                gc.enable()
        return x_next, G

    def markers(self, q: np.ndarray, jacobian: bool, com: bool = False):
        """q [B, 21] -> p_WM [B, 20, 3] (m) (+ ∂p_WM/∂q [B, 20, 3, 21]); with com, the centre
        of mass as an extra last row (21 rows)."""
        if jacobian:
            pj = [self._mk.positions_and_jacobian(qb, com) for qb in q]
            return np.array([p for p, _ in pj]), np.array([j for _, j in pj])
        return np.array([self._mk.positions(qb, com) for qb in q])

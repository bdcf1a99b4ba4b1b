"""Contact inverse kinematics of the synthetic walker (used by gaitdrake.data.synth).

Per frame, a damped Gauss-Newton solve on the skeleton's own foot contact spheres: each stance
foot's touching spheres stay pinned where they touched, on the ground and at the foot's heading
(it rolls heel to toe, never slides or twists), a swing foot clears the ground and is brought
down to rest at its strike within the leg's reach, the legs share the corrections in double
support while the pelvis coasts at its mean velocity, and joint limits hold where they can.
"""
from __future__ import annotations

import itertools
import math

import numpy as np
from pydrake.multibody.tree import JacobianWrtVariable

from gaitdrake.body.skeleton import FEET

# Weights of the per-frame IK: angles track their targets (per rad); contact rows (per m) are
# five orders stiffer, so pins hold to ~0.01 mm while angles give way.
W_ANGLE, W_CONTACT = 1.0, 1.0e5
# Joint limits: stiff, but ten times softer than contact, so that where a long step cannot be
# reached within the limits the feet still hold and the limit gives (reported in the notes).
W_LIMIT = 1.0e4
# A stance foot's heading (per rad): friction stops it twisting about a single contact sphere.
W_HEADING = 1.0e4
# Relative tracking weight of the leg that adapts (trailing in double support, or landing).
SOFT_LEG = 0.01
# How far the supporting leg yields by the strike of the other (exponent of SOFT_LEG).
STANCE_YIELD = 1.0
# Weight (per m) pulling the pelvis to coast at its mean velocity through double support.
PELVIS_COAST = 0.3
# A sphere counts as touching (joins a stance foot's pins) or lifting at this distance (m).
TOUCH_M = 1e-6
# Minimum foot clearance in mid swing (m); measured minimum toe clearance is 1-2 cm
# (Winter 1992, Phys Ther 72:45).
CLEARANCE_M = 0.01
# Largest Gauss-Newton step (rad or m) per iteration.
MAX_STEP = 0.2
# Vertical heel speed at the strike (m/s); measured values are 0.1-0.5 m/s.
HEEL_STRIKE_VZ = 0.25
# Time constant (s) over which a constraint's correction of the angles fades once it is released.
DEVIATION_TAU_S = 0.1
LEG_JOINTS = ("hip_flexion", "hip_adduction", "hip_rotation", "knee_flexion",
              "ankle_dorsiflexion", "subtalar_inversion")


def smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


class Feet:
    """Contact-sphere kinematics of both feet: centres [2, 4, 3] and Jacobians [2, 4, 3, 21]."""

    def __init__(self, sk):
        self.plant = sk.plant
        self.ctx = self.plant.CreateDefaultContext()
        self.kqdot = JacobianWrtVariable.kQDot
        self.bodies = [self.plant.GetBodyByName(FEET[s]) for s in ("l", "r")]
        self.femurs = [self.plant.GetBodyByName(f"femur_{s}") for s in ("l", "r")]
        self.p_BS = [np.stack([f.p_BS for f in sk.foot_spheres if f.side == s], axis=1)
                     for s in ("l", "r")]  # [3, 4]
        self.radius = np.array([[f.radius for f in sk.foot_spheres if f.side == s]
                                for s in ("l", "r")])  # [2, 4]

    def hip(self, q, f: int) -> np.ndarray:
        """[3] hip joint centre of foot f's leg (m) in configuration q."""
        self.plant.SetPositions(self.ctx, q)
        return self.plant.EvalBodyPoseInWorld(self.ctx, self.femurs[f]).translation().copy()

    def eval(self, q, jac: bool = True):
        """q [21] -> (centres [2, 4, 3] (m), their Jacobians [2, 4, 3, 21] or None).

        Also sets self.heading [2] (rad, the feet's long axes about the vertical) and, with
        jac, self.J_heading [2, 21] (the vertical angular velocity rows, its derivative)."""
        self.plant.SetPositions(self.ctx, q)
        world = self.plant.world_frame()
        c = np.empty((2, 4, 3))
        J = np.empty((2, 4, 3, len(q))) if jac else None
        self.heading = np.empty(2)
        if jac:
            self.J_heading = np.empty((2, len(q)))
        for f, body in enumerate(self.bodies):
            X = self.plant.EvalBodyPoseInWorld(self.ctx, body)
            R = X.rotation().matrix()
            c[f] = (R @ self.p_BS[f]).T + X.translation()
            self.heading[f] = math.atan2(R[1, 0], R[0, 0])
            if jac:
                Jf = self.plant.CalcJacobianTranslationalVelocity(
                    self.ctx, self.kqdot, body.body_frame(), self.p_BS[f], world, world)
                J[f] = Jf.reshape(4, 3, -1)  # Drake stacks the points' 3-row blocks
                self.J_heading[f] = self.plant.CalcJacobianAngularVelocity(
                    self.ctx, self.kqdot, body.body_frame(), world, world)[2]
        return c, J


def _solve_frame(feet, q0, target, track, lo, hi, pins, landing, floor, headings, iters=10):
    """Damped Gauss-Newton for one frame's configuration.

    q0: [21] start; target: [21] angle targets; track: [21] tracking weights (0 for the pelvis
    translation); lo, hi: [21] joint limits (rad); pins: {foot: {sphere: anchor [3] centre
    position (m)}}; landing: {foot: (sphere, target centre [3] (m))}; floor: {foot: height
    (m)}: spheres of an unpinned foot (but its landing sphere) are kept at least that high;
    headings: {foot: heading (rad)} held while it stands. Returns (q [21], sphere centres [2, 4, 3] at q).
    """
    q = q0.copy()
    n = len(q)
    active, at_limit = set(), set()
    for _ in range(iters):
        c, J = feet.eval(q)
        rows, res = [np.diag(track)], [track * (q - target)]
        for f, spheres in pins.items():
            for s, anchor in spheres.items():
                rows.append(W_CONTACT * J[f, s]); res.append(W_CONTACT * (c[f, s] - anchor))
            if f in headings:  # friction holds a stance foot's heading: it may not twist
                err = math.remainder(feet.heading[f] - headings[f], 2 * math.pi)
                rows.append(W_HEADING * feet.J_heading[f][None]); res.append(np.array([W_HEADING * err]))
        bottom = c[:, :, 2] - feet.radius
        for f, (s, centre) in landing.items():
            rows.append(W_CONTACT * J[f, s]); res.append(W_CONTACT * (c[f, s] - centre))
        for f, h in floor.items():
            for s in np.flatnonzero(bottom[f] < h):
                if not (f in landing and s == landing[f][0]):
                    active.add((f, s))
        # a floor row once needed stays for the rest of the solve: dropping it as soon as the
        # sphere is lifted makes Gauss-Newton flip between two states
        for f, s in sorted(active):
            rows.append(W_CONTACT * J[f, s, 2][None]); res.append(W_CONTACT * np.array([bottom[f, s] - floor[f]]))
        at_limit.update(np.flatnonzero((q < lo) | (q > hi)).tolist())
        if at_limit:  # sticky as the floor rows, for the same reason
            out = np.array(sorted(at_limit))
            E = np.zeros((len(out), n)); E[np.arange(len(out)), out] = W_LIMIT
            bound = np.where(q[out] < 0.5 * (lo[out] + hi[out]), lo[out], hi[out])
            rows.append(E); res.append(W_LIMIT * (q[out] - bound))
        A = np.vstack(rows); b = np.concatenate(res)
        dq = np.linalg.solve(A.T @ A + 1e-8 * np.eye(n), -A.T @ b)
        big = np.max(np.abs(dq))
        if big > MAX_STEP:  # conflicting rows can overshoot: keep Gauss-Newton local
            dq *= MAX_STEP / big
        q += dq
        if big < 1e-7:
            break
    c, _ = feet.eval(q, jac=False)
    return q, c


def _single_support(feet, target, pins, landing, floor, headings, xyz, lo, hi):
    """The exact solution when one pinned foot and nothing else constrains the frame: the angles
    are their targets and the pelvis translation puts the pivot on its anchor. (None, None) when
    that does not hold (double support, landing, a swing sphere below ground, a limit)."""
    if len(pins) != 1 or landing or np.any(target < lo) or np.any(target > hi):
        return None, None
    (f, spheres), = pins.items()
    if len(spheres) != 1:
        return None, None
    (s, anchor), = spheres.items()
    q = target.copy()
    c, _ = feet.eval(q, jac=False)
    q[xyz] += anchor - c[f, s]
    c = c + (anchor - c[f, s])
    if (np.any(c[1 - f, :, 2] - feet.radius[1 - f] < floor.get(1 - f, 0.0))
            or np.any(c[f, :, 2] - feet.radius[f] < -TOUCH_M)
            or (f in headings and abs(math.remainder(feet.heading[f] - headings[f], 2 * math.pi)) > 1e-6)):
        return None, None
    return q, c


def _solve_contacts(feet, start, target, wk, lo, hi, pins, landing, floor, headings, xyz):
    """Solve a frame with an active set of pinned spheres per stance foot (updated in place).

    A sphere that would sink below the ground joins the set, pinned where it touched (the foot
    rolls onto it); a pinned sphere leaves when, without it, it would rise while no other sphere
    of that foot sinks (heel off, toe off). Returns (q [21], sphere centres [2, 4, 3]).
    """
    def solve(p):
        q, c = _single_support(feet, target, p, landing, floor, headings, xyz, lo, hi)
        return (q, c) if q is not None else _solve_frame(feet, start, target, wk, lo, hi, p,
                                                         landing, floor, headings)

    q, c = solve(pins)
    for _ in range(8):
        changed = False
        for f, spheres in pins.items():
            b = c[f, :, 2] - feet.radius[f]
            for s in range(4):
                if s not in spheres and b[s] < -TOUCH_M:
                    spheres[s] = np.array([c[f, s, 0], c[f, s, 1], feet.radius[f, s]])
                    changed = True
        if changed:
            q, c = solve(pins)
            continue
        for f, spheres in pins.items():
            # three pinned spheres fix a foot, so the heel can only come off together with
            # whatever else is about to lift: try single spheres first, then pairs
            held = sorted(spheres)
            groups = [(s,) for s in held]
            if len(held) >= 3:
                groups += list(itertools.combinations(held, 2))
            for group in groups:
                if len(group) == len(held):
                    continue
                trial = {g: dict(v) for g, v in pins.items()}
                for s in group:
                    del trial[f][s]
                q2, c2 = solve(trial)
                b2 = c2[f, :, 2] - feet.radius[f]
                if (all(b2[s] > TOUCH_M for s in group)
                        and not np.any(np.delete(b2, list(trial[f])) < -TOUCH_M)):
                    for s in group:
                        del spheres[s]
                    q, c = q2, c2
                    changed = True
                    break
        if not changed:
            break
    return q, c


class _Contacts:
    """What the walk carries from frame to frame: the pinned spheres and held headings of the
    stance feet, the landings under way, and the sphere centres of the last two frames."""

    def __init__(self, feet, pins, headings, prev_c):
        self.feet = feet
        self.pins = pins  # foot -> {sphere: anchor centre [3] (m)}
        self.headings = headings  # foot -> heading (rad) held while it stands
        # foot -> (sphere, centre [3] and velocity [3] (m, m/s) when its landing began, aim [3])
        self.land = {}
        self.prev_c, self.prev2_c = prev_c, None
        self.prev_heading = feet.heading.copy()

    def strikes_and_offs(self, k, in_stance):
        """Pin a striking foot where it touched; release a foot that comes off."""
        feet = self.feet
        for f in range(2):
            if in_stance[k, f] and f not in self.pins and k > 0:  # strike: pin where it touched
                s = (self.land[f][0] if f in self.land
                     else int(np.argmin(self.prev_c[f, :, 2] - feet.radius[f])))
                self.pins[f] = {s: np.array([self.prev_c[f, s, 0], self.prev_c[f, s, 1],
                                             feet.radius[f, s]])}
                self.headings[f] = self.prev_heading[f]
                self.land.pop(f, None)
            elif not in_stance[k, f] and f in self.pins:  # foot off
                del self.pins[f]
                self.headings.pop(f, None)

    def landings(self, k, q, q_nom, in_stance, cyc, land_window, dt, window_s, xyz):
        """{foot: (sphere, target centre [3])} of the feet in their landing window at frame k."""
        feet, N = self.feet, len(q_nom)
        landing = {}
        for f in range(2):
            if not in_stance[k, f] and cyc[k, f] > 1 - land_window:
                if f not in self.land:
                    # land on the sphere that is lowest in the curves' pose at the strike
                    ahead = np.flatnonzero(in_stance[k:, f])
                    k_s = k + ahead[0] if len(ahead) else N - 1
                    c_nom, _ = feet.eval(q_nom[k_s], jac=False)  # pelvis translation 0
                    s = int(np.argmin(c_nom[f, :, 2] - feet.radius[f]))
                    v0 = ((self.prev_c[f, s] - self.prev2_c[f, s]) / dt
                          if self.prev2_c is not None else np.zeros(3))
                    # aim where the curves would put the foot: its place relative to the pelvis
                    # at the strike, the pelvis carried on at its present velocity
                    v_pel = (q[k - 1, xyz] - q[k - 2, xyz]) / dt if k > 1 else np.zeros(3)
                    pelvis = q[k - 1, xyz] + v_pel * (k_s - k + 1) * dt
                    aim = pelvis + _reachable(c_nom[f, s], feet.hip(q_nom[k_s], f),
                                              feet.radius[f, s] - pelvis[2])
                    self.land[f] = (s, self.prev_c[f, s].copy(), v0, aim)
                s, p0, v0, aim = self.land[f]
                tau = (cyc[k, f] - (1 - land_window)) / land_window
                landing[f] = (s, _landing_target(p0, v0, aim, feet.radius[f, s], tau, window_s))
        return landing

    def solved(self, c, qk):
        """Record frame k's solution: its sphere centres and the feet's headings."""
        self.prev_c, self.prev2_c = c, self.prev_c
        self.feet.eval(qk, jac=False)
        self.prev_heading = self.feet.heading.copy()


def _first_frame(feet, q_nom0, in_stance0, xyz):
    """The first frame's configuration, with the stance foot's lowest sphere on the ground below
    the pelvis, and the walk's contact state pinned there."""
    q0 = q_nom0.copy()
    c, _ = feet.eval(q0, jac=False)
    f0 = int(np.flatnonzero(in_stance0)[0])
    s0 = int(np.argmin(c[f0, :, 2] - feet.radius[f0]))
    q0[xyz] += np.array([0.0, 0.0, feet.radius[f0, s0]]) - np.array([0.0, 0.0, c[f0, s0, 2]])
    pins = {f0: {s0: np.array([c[f0, s0, 0], c[f0, s0, 1], feet.radius[f0, s0]])}}
    prev_c = feet.eval(q0, jac=False)[0]
    return q0, _Contacts(feet, pins, {f0: float(feet.heading[f0])}, prev_c)


def _leg_weights(k, track, leg_q, pins, landing, cyc, stance_frac, land_window):
    """Frame k's tracking weights [21] and the swing feet's floors {foot: height (m)}.

    The say over the pelvis passes smoothly from the trailing leg to the leading one: the
    supporting leg softens while the other lands, and over double support (progress p) the
    weights go to 1 (leading) and SOFT_LEG (trailing), so the pelvis keeps moving at a strike
    and a released leg carries no correction of its own.
    """
    wk = track.copy()
    floor = {}
    for f in range(2):
        if f not in pins:  # a swing leg adapts to clear the ground
            wk[leg_q[f]] = W_ANGLE * SOFT_LEG
            swing = (cyc[k, f] - stance_frac) / max(1 - land_window - stance_frac, 1e-9)
            if f in landing:  # the rest of the foot stays off the ground until the strike
                tau = (cyc[k, f] - (1 - land_window)) / land_window
                floor[f] = CLEARANCE_M * (1 - tau) ** 2
            else:
                floor[f] = CLEARANCE_M * smoothstep(swing / 0.15)
    for f in landing:  # the supporting leg starts to give way before the strike too
        tau = (cyc[k, f] - (1 - land_window)) / land_window
        wk[leg_q[1 - f]] = W_ANGLE * SOFT_LEG ** (STANCE_YIELD * tau)
    if len(pins) == 2:
        lead = int(np.argmin(cyc[k]))
        p = cyc[k, lead] / max(cyc[k, lead] + stance_frac - cyc[k, 1 - lead], 1e-9)
        wk[leg_q[lead]] = W_ANGLE * SOFT_LEG ** (1 - p)
        wk[leg_q[1 - lead]] = W_ANGLE * SOFT_LEG ** (STANCE_YIELD + (1 - STANCE_YIELD) * p)
    return wk, floor


def _coast(k, wk, target, q, stride_frames, xy):
    """While both feet (or a landing foot) pull on it, the pelvis rather coasts on horizontally
    at its mean velocity of the last stride and the legs adapt: the legs' curves disagree most
    in double support. (Extrapolating the last frame's velocity instead feeds back on itself
    and can run away.) Sets wk and target in place."""
    m = min(k - 1, stride_frames)
    wk[xy] = W_ANGLE * PELVIS_COAST
    target[xy] = q[k - 1, xy] + (q[k - 1, xy] - q[k - 1 - m, xy]) / m


def walk(sk, q_nom, phases, stance_frac, dt, land_window=0.12):
    """Per-frame IK over a nominal trajectory.

    q_nom: [N, 21]; phases: [N, 2] gait phase (cycles) of the l and r foot, 0 at its strike;
    stance_frac: fraction of the cycle in stance; dt: frame step (s). The first frame must be in single support.
    Returns q [N, 21] and stance [N, 2] bool.
    """
    L = sk.layout
    xyz = L.base_xyz_q
    feet = Feet(sk)
    N = len(q_nom)
    track = np.full(L.nq, W_ANGLE); track[xyz] = 0.0
    leg_q = [np.array([L.q_index(f"{j}_{side}") for j in LEG_JOINTS]) for side in ("l", "r")]
    lo, hi = sk.q_limits()
    cyc = np.mod(phases, 1.0)
    in_stance = cyc < stance_frac
    if in_stance[0].all() or not in_stance[0].any():
        raise ValueError("the walk must start in single support")
    q = np.empty_like(q_nom)
    q0, state = _first_frame(feet, q_nom[0], in_stance[0], xyz)
    fade = math.exp(-dt / DEVIATION_TAU_S)
    stride_s = dt / max(float(np.median(np.diff(phases[:, 1]))), 1e-9)
    window_s = land_window * stride_s
    stride_frames = max(1, int(round(stride_s / dt)))
    for k in range(N):
        state.strikes_and_offs(k, in_stance)
        landing = state.landings(k, q, q_nom, in_stance, cyc, land_window, dt, window_s, xyz)
        # targets carry the previous frame's deviation from the curves, fading with DEVIATION_TAU_S:
        # constraints that start or stop (strike, foot off, landing) then move the body smoothly
        target = q_nom[k] + (fade * (q[k - 1] - q_nom[k - 1]) if k else 0.0)
        target[xyz] = 0.0
        wk, floor = _leg_weights(k, track, leg_q, state.pins, landing, cyc, stance_frac,
                                 land_window)
        if k > 1 and PELVIS_COAST and (len(state.pins) == 2 or landing):
            _coast(k, wk, target, q, stride_frames, xyz[:2])
        start = 2 * q[k - 1] - q[k - 2] if k > 1 else (q[k - 1] if k else q0)
        qk, c = _solve_contacts(feet, start, target, wk, lo, hi, state.pins, landing, floor,
                                state.headings, xyz)
        q[k] = qk
        state.solved(c, qk)
    return q, in_stance


def _reachable(c, hip, z):
    """Where a sphere at c [3] (m, relative to the pelvis origin) lands if it must reach height
    z (m, same frame) with the same distance from the hip centre hip [3]: a leg too short (or
    long) for the ground swings back (or forward) instead of stretching past its length."""
    r = c - hip
    length = float(np.linalg.norm(r))
    vertical = min(hip[2] - z, 0.98 * length)
    lateral = r[1]
    forward = math.sqrt(max(length**2 - vertical**2 - lateral**2, 0.0))
    return np.array([hip[0] + math.copysign(forward, r[0]), c[1], z])


def _landing_target(p0, v0, aim, radius, tau, window_s):
    """Centre [3] (m) of a landing sphere at fraction tau of the landing window (window_s, s).

    Cubic Hermite from where the sphere was (p0 [3], moving at v0 [3] m/s) to the ground
    (centre at its radius) below `aim` [3] (m), arriving at rest horizontally (so the
    stance pin starts without slip) and at HEEL_STRIKE_VZ downwards (so the heel does not skim
    the ground before the strike).
    """
    tau = float(np.clip(tau, 0.0, 1.0))
    h00, h10, h01 = 2 * tau**3 - 3 * tau**2 + 1, tau**3 - 2 * tau**2 + tau, -2 * tau**3 + 3 * tau**2
    h11 = tau**3 - tau**2
    p1 = np.array([aim[0], aim[1], radius])
    m0, m1 = window_s * v0, np.zeros(3)
    # vertical tangents clamped so that the descent is monotone (Fritsch & Carlson 1980): the
    # sphere must not dip to the ground early and skim along it
    drop = max(p0[2] - radius, 0.0)
    m0[2] = float(np.clip(m0[2], -3 * drop, 0.0))
    m1[2] = -min(window_s * HEEL_STRIKE_VZ, 3 * drop)
    out = h00 * p0 + h10 * m0 + h01 * p1 + h11 * m1
    out[2] = max(out[2], radius)
    return out

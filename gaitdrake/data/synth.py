"""The built-in synthetic corpus: kinematic gait on the skeleton, driven by normative curves.

Joint and pelvis angles come from the Schwartz et al. (2008) normative curves
(gaitdrake/resources/normative.json), interpolated between the five speed classes by dimensionless
speed, with per-subject style offsets, mild left/right asymmetry and a hip amplitude scaled to
give the stride length speed x stride time (or, by default in the corpus, at the cadence that
the curves' own stride gives). The pelvis translation, and small corrections of every angle,
come from a per-frame inverse-kinematics solve (damped Gauss-Newton on the skeleton's own
contact spheres): each stance foot's touching spheres stay pinned where they touched, on the
ground and at the foot's heading (it rolls heel to toe, never slides or twists), a swing foot
clears the ground by 1 cm and is brought down to rest at its strike within the leg's reach, the
legs share the corrections in double support while the pelvis coasts at its mean velocity, and
joint limits hold (where they cannot, with the feet, the notes say so). Markers are the
skeleton's forward kinematics plus soft-tissue artefact, ~1 mm noise and occasional gaps.

Clinical (Plug-in-Gait) -> model mapping, signs checked against the model's conventions:
pelvis pitch = tilt − tilt0 (tilt0: the ASIS-PSIS tilt of the model pelvis at zero pitch, ~7°),
hip flexion = PiG hip flexion − tilt0 (PiG measures it from the tilted pelvis frame), roll and
yaw from the two sides' obliquity/rotation curves, knee and ankle as they are, lumbar joints
counter-rotating the pelvis (trunk upright with a small forward lean), subtalar small.
"""
from __future__ import annotations

import functools
import hashlib
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.signal import butter, filtfilt, savgol_filter

from gaitdrake import resources
from gaitdrake.body.skeleton import GRAVITY, JOINTS, MARKERS, MarkerKinematics, Subject, load
from gaitdrake.data.cycles import _runs
from gaitdrake.data.synth_contact import Feet, smoothstep, walk
from gaitdrake.errors import DataError
from gaitdrake.io.c3d import write_c3d
from gaitdrake.io.mocap import read_trial
from gaitdrake.io.records import ForcePlates, GaitEvent, Trial

NORMATIVE_PATH = resources.path("normative.json")
CLASSES = ("VerySlow", "Slow", "Free", "Fast", "VeryFast")
# Typical dimensionless speed v / sqrt(g L) of each class (L: leg length = hip joint centre
# height). ASSUMPTION: the class midpoints of equal-width bins over 0.1-0.75, consistent with
# Schwartz et al. 2008 grouping children by dimensionless speed; not copied from the paper.
CLASS_SPEED = (0.16, 0.30, 0.43, 0.57, 0.70)
# Stance fraction per class. ASSUMPTION: the usual decline of stance with speed
# (about 0.60 at free speed; e.g. Perry & Burnfield 2010), not read from the curves.
CLASS_STANCE = (0.66, 0.63, 0.60, 0.58, 0.56)
# Soft-tissue artefact amplitude per marker (m): thigh and shank wobble most (Leardini et al.
# 2005, Gait Posture 21:212 report up to 1-3 cm on the thigh; we stay mild).
STA_AMPLITUDE_M = {"THI": 0.006, "KNE": 0.004, "TIB": 0.005, "ASI": 0.002, "PSI": 0.002,
                   "ANK": 0.002, "HEE": 0.0015, "TOE": 0.0015, "C7": 0.002, "T10": 0.002,
                   "CLAV": 0.002, "STRN": 0.002}
# Per-subject style: constant offsets of each curve (in its mean SD) and amplitude scales (1 ± x).
STYLE_SD, STYLE_SCALE = 0.35, 0.08


@functools.lru_cache(maxsize=1)
def normative() -> dict:
    """The compacted normative curves: {class: {variable: (mean [51], sd [51])}} in degrees."""
    d = json.loads(NORMATIVE_PATH.read_text())
    out = {c: {k: (np.array(v["mean"]), np.array(v["sd"])) for k, v in d["curves"][c].items()}
           for c in CLASSES}
    return {"percent": np.array(d["percent_of_cycle"], float), "curves": out,
            "source": d["source"], "licence": d["licence"]}


@dataclass(frozen=True)
class SynthSubject:
    """A synthetic walker: name, height_m (m), mass_kg (kg), asymmetry (-0.2..0.2, signed: left
    amplitude scaled by 1 − a/2, right by 1 + a/2, left phase shifted by a/20 of a cycle),
    style_seed (per-subject offsets of the curves, in units of their SD), trunk_lean_deg."""

    name: str
    height_m: float
    mass_kg: float
    asymmetry: float = 0.0
    style_seed: int = 0
    trunk_lean_deg: float = 3.0


@dataclass(frozen=True)
class SynthResult:
    """A generated trial and its ground truth.

    trial: the Trial (markers with artefact, noise and gaps; events; force plates)
    q: [T, 21] true configurations (rad, m) in the overground frame (before any treadmill shift)
    stance: [T, 2] bool, True while the foot (FEET order: l, r) is pinned to the ground
    speed_m_s: achieved mean pelvis speed over whole strides (m/s); stride_length_m (m)
    cadence_steps_per_min: exact (the generator's clock)
    """

    trial: Trial
    q: np.ndarray
    stance: np.ndarray
    speed_m_s: float
    stride_length_m: float
    cadence_steps_per_min: float


def class_weights(v_star: float) -> np.ndarray:
    """[5] weights of the speed classes for dimensionless speed v_star (linear, clamped)."""
    w = np.zeros(len(CLASSES))
    x = float(np.clip(v_star, CLASS_SPEED[0], CLASS_SPEED[-1]))
    i = int(np.clip(np.searchsorted(CLASS_SPEED, x) - 1, 0, len(CLASSES) - 2))
    a = (x - CLASS_SPEED[i]) / (CLASS_SPEED[i + 1] - CLASS_SPEED[i])
    w[i], w[i + 1] = 1 - a, a
    return w


class _Curves:
    """Periodic normative curves blended by class weights: value(var, phase [N]) in rad."""

    def __init__(self, weights: np.ndarray, offsets: dict, scales: dict):
        n = normative()
        self.pct = n["percent"] / 100.0
        self.mean = {}
        for var in n["curves"]["Free"]:
            m = sum(w * n["curves"][c][var][0] for w, c in zip(weights, CLASSES))
            sd = sum(w * n["curves"][c][var][1] for w, c in zip(weights, CLASSES))
            avg = m.mean()
            self.mean[var] = np.radians(avg + scales.get(var, 1.0) * (m - avg)
                                        + offsets.get(var, 0.0) * sd.mean())

    def __call__(self, var: str, phase: np.ndarray, amp: float = 1.0) -> np.ndarray:
        y = self.mean[var]
        avg = y.mean()
        # the curve's last row (100 %) repeats the first: interpolate periodically on [0, 1)
        v = np.interp(np.mod(phase, 1.0), self.pct, y)
        return avg + amp * (v - avg)


def _leg_length(sk) -> float:
    """Hip joint centre height above the soles in the zero pose (m)."""
    plant = sk.plant
    ctx = plant.CreateDefaultContext()
    hip = plant.EvalBodyPoseInWorld(ctx, plant.GetBodyByName("femur_r")).translation()
    low = min(plant.EvalBodyPoseInWorld(ctx, plant.get_body(s.body_index)).multiply(s.p_BS)[2]
              - s.radius for s in sk.foot_spheres)
    return float(hip[2] - low)


def _tilt0(sk) -> float:
    """PiG pelvic tilt (rad) of the model pelvis at zero pitch, from its ASIS and PSIS markers."""
    p = MarkerKinematics(sk).positions(np.zeros(sk.layout.nq))
    asis = 0.5 * (p[MARKERS.index("LASI")] + p[MARKERS.index("RASI")])
    psis = 0.5 * (p[MARKERS.index("LPSI")] + p[MARKERS.index("RPSI")])
    return math.atan2(psis[2] - asis[2], asis[0] - psis[0])


def _nominal(sk, subject: SynthSubject, speed: float, cadence: float, t: np.ndarray,
             phase0: float, hip_amp: float, rng_style, rng_trial):
    """Nominal q [T, 21] (pelvis translation zero), phases [T, 2] (l, r) and stance fraction."""
    L = sk.layout
    v_star = speed / math.sqrt(GRAVITY * _leg_length(sk))
    w = class_weights(v_star)
    stance = float(w @ np.array(CLASS_STANCE))
    variables = ("pelvis_tilt", "pelvis_obliquity", "pelvis_rotation", "hip_flexion",
                 "hip_adduction", "hip_rotation", "knee_flexion", "ankle_dorsiflexion")
    offsets = {v: STYLE_SD * rng_style.standard_normal() + 0.08 * rng_trial.standard_normal()
               for v in variables}
    scales = {v: 1.0 + STYLE_SCALE * rng_style.standard_normal() for v in variables}
    scales["hip_flexion"] = hip_amp * scales["hip_flexion"]
    curves = _Curves(w, offsets, scales)
    f = cadence / 120.0  # strides per second
    a = subject.asymmetry
    ph_r = phase0 + f * t
    ph_l = ph_r - 0.5 - a / 20.0
    amp = {"r": 1 + a / 2, "l": 1 - a / 2}
    tilt0 = _tilt0(sk)
    q = np.zeros((len(t), L.nq))
    tilt = 0.5 * (curves("pelvis_tilt", ph_r, amp["r"]) + curves("pelvis_tilt", ph_l, amp["l"]))
    roll = 0.5 * (curves("pelvis_obliquity", ph_l, amp["l"]) - curves("pelvis_obliquity", ph_r, amp["r"]))
    yaw = 0.5 * (curves("pelvis_rotation", ph_r, amp["r"]) - curves("pelvis_rotation", ph_l, amp["l"]))
    # the curves' mean rotation/obliquity would make the walker turn or lean: keep the average 0
    roll -= roll.mean()
    yaw -= yaw.mean()
    pitch = tilt - tilt0
    q[:, L.q_index("pelvis_rx")] = roll
    q[:, L.q_index("pelvis_ry")] = pitch
    q[:, L.q_index("pelvis_rz")] = yaw
    for side, ph in (("l", ph_l), ("r", ph_r)):
        q[:, L.q_index(f"hip_flexion_{side}")] = curves("hip_flexion", ph, amp[side]) - tilt0
        q[:, L.q_index(f"hip_adduction_{side}")] = curves("hip_adduction", ph, amp[side])
        q[:, L.q_index(f"hip_rotation_{side}")] = curves("hip_rotation", ph, amp[side])
        q[:, L.q_index(f"knee_flexion_{side}")] = curves("knee_flexion", ph, amp[side])
        q[:, L.q_index(f"ankle_dorsiflexion_{side}")] = curves("ankle_dorsiflexion", ph, amp[side])
        q[:, L.q_index(f"subtalar_inversion_{side}")] = math.radians(1.5 * rng_style.standard_normal())
    lean = math.radians(subject.trunk_lean_deg)
    # lumbar extension tips the trunk backwards, pelvis pitch forwards: their difference is the lean
    q[:, L.q_index("lumbar_extension")] = pitch - lean
    q[:, L.q_index("lumbar_bending")] = -roll
    q[:, L.q_index("lumbar_rotation")] = -1.3 * yaw
    lo, hi = sk.q_limits()
    return np.clip(q, lo, hi), np.stack([ph_l, ph_r], axis=1), stance


def _start_phase(rng) -> float:
    """Right-foot phase at the first generated frame: mid single support, so no pin is guessed."""
    return float(rng.uniform(0.2, 0.32))


def _simulate(sk, subject, speed, cadence, t, phase0, hip_amp, seed):
    rng_style = np.random.default_rng([subject.style_seed, 7])
    rng_trial = np.random.default_rng([seed, 11])
    q_nom, phases, stance_frac = _nominal(sk, subject, speed, cadence, t, phase0, hip_amp,
                                          rng_style, rng_trial)
    q, stance = walk(sk, q_nom, phases, stance_frac, float(t[1] - t[0]))
    return q, stance, phases, stance_frac


def _pelvis_speed(sk, q, t) -> float:
    """Mean horizontal pelvis speed (m/s) over the trajectory q [N, 21] at times t [N] (s)."""
    xy = q[:, sk.layout.base_xyz_q[:2]]
    return float(np.hypot(*(xy[-1] - xy[0])) / (t[-1] - t[0]))


def _soft_tissue(t, f_stride, rng) -> np.ndarray:
    """[T, 20, 3] smooth marker wobble (m): first and second stride harmonics, random phase and
    direction per marker, amplitude by segment (STA_AMPLITUDE_M)."""
    out = np.zeros((len(t), len(MARKERS), 3))
    for j, name in enumerate(MARKERS):
        key = next(k for k in STA_AMPLITUDE_M if name.endswith(k))
        for h, a in ((1, 1.0), (2, 0.5)):
            d = rng.standard_normal(3)
            d /= np.linalg.norm(d)
            phase = rng.uniform(0, 2 * np.pi)
            out[:, j] += (a * STA_AMPLITUDE_M[key] * np.sin(2 * np.pi * h * f_stride * t + phase))[:, None] * d
    return out


def _events(phases, t, stance_frac) -> tuple[GaitEvent, ...]:
    """Foot strikes (phase crosses an integer) and offs (crosses k + stance_frac), sub-frame."""
    ev = []
    for f, side in enumerate(("l", "r")):
        ph = phases[:, f]
        for kind, shift in (("foot_strike", 0.0), ("foot_off", stance_frac)):
            x = ph - shift
            for k in range(int(np.floor(x[0])) + 1, int(np.floor(x[-1])) + 1):
                te = float(np.interp(k, x, t))
                if t[0] <= te <= t[-1]:
                    ev.append(GaitEvent(side, kind, te))
    return tuple(sorted(ev, key=lambda e: e.time_s))


def _com_and_foot_cops(sk, q, stance, feet):
    """Centre of mass [T, 3] (m) and each stance foot's COP [T, 2, 3] (m, NaN in swing): the mean
    bottom point of its spheres within 2 mm of the lowest."""
    plant = sk.plant
    ctx = plant.CreateDefaultContext()
    com = np.empty((len(q), 3))
    cop_f = np.full((len(q), 2, 3), np.nan)
    for k in range(len(q)):
        plant.SetPositions(ctx, q[k])
        com[k] = plant.CalcCenterOfMassPositionInWorld(ctx)
        c, _ = feet.eval(q[k], jac=False)
        for f in range(2):
            if stance[k, f]:
                b = c[f, :, 2] - feet.radius[f]
                near = b < b.min() + 0.002
                pts = c[f, near].copy()
                pts[:, 2] = 0.0
                cop_f[k, f] = pts.mean(axis=0)
    return com, cop_f


def _load_share(stance) -> np.ndarray:
    """[T, 2] each foot's share of the ground reaction: 1 in single stance, moving smoothly from
    the trailing to the leading foot over double support."""
    share = stance.astype(float)
    for k0, k1 in _runs(stance.all(axis=1)):
        if k0 == 0 or k1 == len(stance):
            continue
        lead = int(np.flatnonzero(~stance[k0 - 1])[0]) if (~stance[k0 - 1]).any() else 0
        s = smoothstep((np.arange(k0, k1) - k0 + 0.5) / (k1 - k0))
        share[k0:k1, lead], share[k0:k1, 1 - lead] = s, 1 - s
    return share


def _plate_centres(stance, cop_f):
    """Centres [3] of two plates, under the right stance nearest mid-trial and the next left one
    (whole stances only); None when the trial holds no whole stance of each foot."""
    T = len(stance)
    whole = {f: [(a, b) for a, b in _runs(stance[:, f]) if a > 0 and b < T] for f in range(2)}
    if not whole[0] or not whole[1]:
        return None
    mid = T // 2
    r_stance = min(whole[1], key=lambda ab: abs(0.5 * (ab[0] + ab[1]) - mid))
    l_after = [ab for ab in whole[0] if ab[0] > r_stance[0]] or whole[0]
    l_stance = l_after[0]
    return [np.nanmean(cop_f[a:b, f], axis=0) for f, (a, b) in ((1, r_stance), (0, l_stance))]


def _upsample(y, upsample):
    """[T, 3] -> [T upsample, 3], linear between marker frames."""
    k = np.arange(len(y))
    k_up = np.arange(len(y) * upsample) / upsample
    return np.stack([np.interp(k_up, k, y[:, i]) for i in range(y.shape[1])], axis=1)


def _upsample_cop(y, upsample):
    """[T, 3] -> [T upsample, 3]; NaN (unloaded) where the nearest marker frame is NaN."""
    k = np.arange(len(y))
    k_up = np.arange(len(y) * upsample) / upsample
    ok = np.isfinite(y).all(axis=1)
    out = np.full((len(k_up), 3), np.nan)
    near = np.clip(np.round(k_up).astype(int), 0, len(y) - 1)
    fill = ok[near]
    if ok.sum() >= 2:
        for i in range(3):
            out[fill, i] = np.interp(k_up[fill], k[ok], y[ok, i])
    return out


def _force_plates(sk, q, stance, t, feet, plate_size=(0.5, 0.45), upsample=10):
    """Two force plates under one right and the next left stance, from m (a_COM − g).

    The total ground reaction is split between the feet in double support by a load share that
    moves smoothly from the trailing to the leading foot; each foot's COP is the mean bottom
    point of its spheres within 2 mm of the ground. Returns (ForcePlates at upsample x the
    marker rate (the C3D writer wants an integer number of analog samples per marker frame),
    description) or (None, reason) when no whole stance of each side fits.
    """
    com, cop_f = _com_and_foot_cops(sk, q, stance, feet)
    dt = t[1] - t[0]
    # a 6 Hz low-pass (the usual cut-off for gait kinematics) before differentiating twice:
    # the kinematic walk's acceleration has steps where the rolling foot changes sphere
    b, a = butter(4, 6.0 * 2 * dt)
    acc = savgol_filter(filtfilt(b, a, com, axis=0), 9, 3, deriv=2, delta=dt, axis=0)
    total = sk.mass_kg * (acc + np.array([0.0, 0.0, GRAVITY]))
    share = _load_share(stance)
    plates = _plate_centres(stance, cop_f)
    if plates is None:
        return None, "no whole stance of each foot within the trial: no force plates"
    hx, hy = plate_size[0] / 2, plate_size[1] / 2
    grf = np.zeros((2, len(t), 3))
    cop = np.full((2, len(t), 3), np.nan)
    for p, centre in enumerate(plates):
        for f in range(2):
            inside = (stance[:, f] & (np.abs(cop_f[:, f, 0] - centre[0]) < hx)
                      & (np.abs(cop_f[:, f, 1] - centre[1]) < hy) & (share[:, f] > 0))
            grf[p] += np.where(inside, share[:, f], 0.0)[:, None] * total
            cop[p][inside] = cop_f[inside, f]  # plates are a step apart: one foot at a time
    fp = ForcePlates(grf=np.stack([_upsample(g, upsample) for g in grf]),
                     cop=np.stack([_upsample_cop(c, upsample) for c in cop]),
                     free_moment=np.zeros((2, len(t) * upsample)), rate_hz=upsample / dt)
    desc = (f"force plates: 2 ({plate_size[0]} x {plate_size[1]} m areas) centred at "
            + ", ".join(f"({c[0]:.3f}, {c[1]:.3f})" for c in plates)
            + " m under a right then a left stance; GRF = m (a_COM - g) shared between the feet"
              " in double support; free moment 0; COP NaN while unloaded")
    return fp, desc


def check_walk(sk, q, dt, subject, speed, seed):
    """Refuse a walk the per-frame IK did not hold together (it can, far from the curves'
    natural stride): non-finite values, a pelvis surging beyond 3 x speed + 1 m/s, or a foot
    sphere more than 2 mm below the ground."""
    xyz = sk.layout.base_xyz_q
    surge = float(np.max(np.abs(np.diff(q[:, xyz[:2]], axis=0)))) / dt if len(q) > 1 else 0.0
    feet = Feet(sk)
    low = min(float(np.min(feet.eval(qk, jac=False)[0][..., 2] - feet.radius)) for qk in q)
    if not np.isfinite(q).all() or surge > 3 * speed + 1.0 or low < -0.002:
        raise DataError(f"synthetic subject {subject.name!r} (seed {seed}, {speed:.3f} m/s): the "
                        f"walk did not hold together (pelvis {surge:.2f} m/s, lowest foot point "
                        f"{1e3 * low:.1f} mm); try another seed, speed or cadence")


def _validate(subject: SynthSubject, speed, cadence, seconds, rate_hz):
    checks = (("height_m", subject.height_m, 1.0, 2.3), ("mass_kg", subject.mass_kg, 20.0, 200.0),
              ("asymmetry", subject.asymmetry, -0.3, 0.3), ("speed_m_s", speed, 0.3, 2.5),
              ("cadence_steps_per_min", cadence, 50.0, 170.0), ("seconds", seconds, 0.5, 120.0),
              ("rate_hz", rate_hz, 50.0, 1000.0))
    for name, v, lo, hi in checks:
        if not (lo <= v <= hi):
            raise DataError(f"synthetic subject {subject.name!r}: {name}={v} is outside {lo}-{hi}")


@dataclass(frozen=True)
class _Walked:
    """One whole walk at a hip amplitude and cadence, its warm-up dropped."""

    error: float  # |achieved - requested speed| (m/s)
    speed: float  # achieved pelvis speed over whole right strides (m/s)
    hip_amp: float
    cadence: float
    q: np.ndarray
    stance: np.ndarray
    phases: np.ndarray
    stance_frac: float
    events: tuple


def _walk_once(sk, subject, speed_m_s, amp, cadence, phase0, warm_cycles, rate_hz, n,
               seed) -> _Walked:
    """Simulate warm-up plus n frames at hip amplitude amp and cadence (steps/min); keep n."""
    dt = 1.0 / rate_hz
    f = cadence / 120.0
    n_warm = int(round(warm_cycles / f * rate_hz))
    t_all = (np.arange(n_warm + n) - n_warm) * dt
    # _nominal's clock is phase0 + f t: start the warm-up at phase0
    q, stance, phases, frac = _simulate(sk, subject, speed_m_s, cadence, t_all,
                                        phase0 - f * t_all[0], amp, seed)
    q, stance, phases, t = q[n_warm:], stance[n_warm:], phases[n_warm:], t_all[n_warm:]
    events = _events(phases, t, frac)
    strikes = [e.time_s for e in events if e.side == "r" and e.kind == "foot_strike"]
    k0, k1 = ((int(round(s * rate_hz)) for s in (strikes[0], strikes[-1]))
              if len(strikes) >= 2 else (0, n - 1))
    v = _pelvis_speed(sk, q[k0:k1 + 1], t[k0:k1 + 1])
    return _Walked(abs(v - speed_m_s), v, amp, cadence, q, stance, phases, frac, events)


def _fit_stride(walk_at, speed_m_s, cadence, natural, height_m) -> _Walked:
    """The walk whose speed is nearest speed_m_s, of up to three; walk_at(amp, cadence) walks.

    The stride length follows from the hip amplitude, nearly in proportion but not smoothly
    (the feet's contact sets change with it), and not from the timing: proportional steps on
    whole walks, the best kept. Picking the cadence (natural), start at amplitude 1 and move the
    cadence first, within ±10 % of natural_cadence; else guess strides of 0.78 body heights.
    """
    best = None
    if natural:
        amp, lo_c, hi_c = 1.0, 0.9 * cadence, 1.1 * cadence
    else:
        amp = float(np.clip(speed_m_s * 120.0 / cadence / (0.78 * height_m), 0.6, 1.6))
    for _ in range(3):
        out = walk_at(amp, cadence)
        best = out if best is None or out.error < best.error else best
        if best.error < 0.015 * speed_m_s:
            break
        ratio = speed_m_s / max(out.speed, 1e-3)
        if natural:
            wanted = cadence * ratio
            cadence = float(np.clip(wanted, lo_c, hi_c))
            ratio = wanted / cadence
        amp = float(np.clip(amp * ratio, 0.6, 1.6))
    return best


def _limit_note(sk, q) -> str | None:
    """A note on the frames where the feet's contact forced a joint past its limit, or None."""
    jq = sk.layout.joint_q
    lo_deg, hi_deg = np.degrees(sk.joint_lower), np.degrees(sk.joint_upper)
    over = np.maximum(np.degrees(q[:, jq]) - hi_deg, lo_deg - np.degrees(q[:, jq]))
    if not np.any(over > 0.01):
        return None
    j = int(np.argmax(over.max(axis=0)))
    return (f"synthetic: joint limits exceeded on {int(np.any(over > 0.01, axis=1).sum())}"
            f" frame(s), most by {JOINTS[j]} ({over[:, j].max():.1f} deg): the feet's"
            " contact takes precedence")


def _gaps(rng, mask, t, rate_hz) -> str | None:
    """Knock Poisson(1.5) gaps of 2 frames to 0.3 s out of random markers (mask, in place);
    the note listing them, or None."""
    made = []
    for _ in range(int(rng.poisson(1.5))):
        j = int(rng.integers(len(MARKERS)))
        length = int(rng.integers(2, max(3, int(0.3 * rate_hz))))
        a = int(rng.integers(0, max(1, len(t) - length)))
        mask[a:a + length, j] = False
        made.append(f"{MARKERS[j]} {t[a]:.2f}-{t[min(a + length, len(t)) - 1]:.2f} s")
    return "synthetic gaps: " + "; ".join(made) if made else None


def _walk_note(subject, speed_m_s, cadence_requested, w: _Walked, stride, seed) -> str:
    requested = ("natural cadence" if cadence_requested is None
                 else f"{cadence_requested:.2f} steps/min")
    return (f"synthetic: {subject.name}, {subject.height_m:.3f} m, {subject.mass_kg:.1f} kg, "
            f"asymmetry {subject.asymmetry:+.3f}; requested {speed_m_s:.3f} m/s at "
            f"{requested}, achieved {w.speed:.3f} m/s at {w.cadence:.2f} steps/min (stride "
            f"{stride:.3f} m, hip amplitude x{w.hip_amp:.3f}); stance fraction "
            f"{w.stance_frac:.3f}; seed {seed}")


def generate(subject: SynthSubject, speed_m_s: float, cadence_steps_per_min: float | None = None,
             *, seconds: float = 3.0, rate_hz: float = 100.0, seed: int = 0,
             treadmill_belt_m_s: float | None = None, force_plates: bool = True,
             noise_m: float = 0.001, gaps: bool = True) -> SynthResult:
    """One synthetic trial with its ground truth (see SynthResult); deterministic by seed.

    speed_m_s (m/s) picks the normative class blend. cadence_steps_per_min None: the cadence
    at which the curves' own stride (hip amplitude 1, the most self-consistent gait) gives that
    speed; a given cadence instead scales the hip amplitude to the stride length speed x stride
    time, which costs some consistency between the legs far from amplitude 1 (the stance leg
    then yields more at the strikes). seconds (s) of data at rate_hz (Hz); noise_m: RMS 3-D
    marker noise (m). treadmill_belt_m_s: express the markers in a lab frame in which the
    ground (belt) moves backwards at that speed (m/s), so the pelvis barely progresses; no
    force plates then (an instrumented treadmill is not modelled).
    """
    natural = cadence_steps_per_min is None
    cadence = natural_cadence(speed_m_s, subject.height_m) if natural else cadence_steps_per_min
    _validate(subject, speed_m_s, cadence, seconds, rate_hz)
    wall = time.perf_counter()
    sk = load(Subject(subject.height_m, subject.mass_kg))
    L = sk.layout
    rng = np.random.default_rng([seed, 3])
    phase0 = _start_phase(rng)
    warm_cycles = 1.5 + rng.uniform(0.0, 1.0)  # random phase at t = 0, transients dropped
    dt = 1.0 / rate_hz
    n = int(round(seconds * rate_hz)) + 1
    w = _fit_stride(lambda amp, cad: _walk_once(sk, subject, speed_m_s, amp, cad, phase0,
                                                warm_cycles, rate_hz, n, seed),
                    speed_m_s, cadence, natural, subject.height_m)
    q, stance = w.q, w.stance
    check_walk(sk, q, dt, subject, speed_m_s, seed)
    t = np.arange(n) * dt
    # lab placement: the walk crosses x = 0 at mid-trial, along y = 0 on average
    xy = q[:, L.base_xyz_q[:2]]
    q[:, L.base_xyz_q[:2]] -= np.array([xy[len(t) // 2, 0], xy[:, 1].mean()])
    stride = w.speed * 120.0 / w.cadence
    limit_note = _limit_note(sk, q)
    mk = MarkerKinematics(sk)
    p_clean = np.stack([mk.positions(qk) for qk in q])
    rng_m = np.random.default_rng([seed, subject.style_seed, 5])
    p = (p_clean + _soft_tissue(t, w.cadence / 120.0, rng_m)
         + rng_m.normal(0.0, noise_m / math.sqrt(3), p_clean.shape))
    mask = np.ones(p.shape[:2], bool)
    notes = [_walk_note(subject, speed_m_s, cadence_steps_per_min, w, stride, seed),
             f"synthetic: curves {normative()['source']} ({normative()['licence']})"]
    notes += [m for m in (limit_note, _gaps(rng_m, mask, t, rate_hz) if gaps else None) if m]
    fp = None
    if force_plates and treadmill_belt_m_s is None:
        fp, desc = _force_plates(sk, q, stance, t, Feet(sk))
        notes.append(desc)
    if treadmill_belt_m_s is not None:
        p[..., 0] -= treadmill_belt_m_s * t[:, None]
        notes.append(f"synthetic treadmill: belt {treadmill_belt_m_s:.3f} m/s backwards in the lab")
    p[~mask] = np.nan
    notes.append(f"synthetic: generated in {time.perf_counter() - wall:.2f} s")
    trial = Trial(marker_names=MARKERS, p_WM=p, mask=mask, rate_hz=rate_hz,
                  interpolated=np.zeros_like(mask), height_m=subject.height_m,
                  mass_kg=subject.mass_kg, subject=subject.name, events=w.events, force_plates=fp,
                  source=f"synth:{subject.name}:seed{seed}", notes=tuple(notes))
    return SynthResult(trial=trial, q=q, stance=stance, speed_m_s=w.speed, stride_length_m=stride,
                       cadence_steps_per_min=w.cadence)


def generate_trial(subject: SynthSubject, speed_m_s: float,
                   cadence_steps_per_min: float | None = None, *,
                   seconds: float = 3.0, rate_hz: float = 100.0, seed: int = 0,
                   treadmill_belt_m_s: float | None = None, force_plates: bool = True) -> Trial:
    """The Trial of `generate` (markers in m, model frame, events, optional force plates);
    cadence None picks the subject's natural cadence for that speed (see `generate`)."""
    return generate(subject, speed_m_s, cadence_steps_per_min, seconds=seconds, rate_hz=rate_hz,
                    seed=seed, treadmill_belt_m_s=treadmill_belt_m_s,
                    force_plates=force_plates).trial


def natural_cadence(speed_m_s: float, height_m: float) -> float:
    """Cadence (steps/min) of an adult walking at speed_m_s (m/s) with height_m (m); the
    generator's first guess when it picks the cadence itself.

    Stride length 1.42 m (H / 1.75 m)(v / 1.3 m/s)^0.55: a typical adult at 1.3 m/s walks at
    ~110 steps/min, stride grows with height and sub-linearly with speed (Grieve 1968's form).
    """
    stride = 1.42 * (height_m / 1.75) * (speed_m_s / 1.3) ** 0.55
    return 120.0 * speed_m_s / stride


def corpus_plan(subjects: int = 8, trials: int = 3, seed: int = 0) -> list[dict]:
    """The deterministic list of dict(subject, speed_m_s, cadence_steps_per_min (None: the
    walker's natural cadence), seed) of a corpus: heights 1.50-1.95 m, BMI 19-28 (mass clipped
    to 50-100 kg), asymmetry within ±0.1, speeds around a height-scaled free speed ± 20 %."""
    rng = np.random.default_rng([seed, 1])
    plan = []
    for i in range(subjects):
        h = float(rng.uniform(1.50, 1.95))
        m = float(np.clip(rng.uniform(19.0, 28.0) * h * h, 50.0, 100.0))
        subj = SynthSubject(name=f"Synth{i + 1:02d}", height_m=round(h, 3), mass_kg=round(m, 1),
                            asymmetry=round(float(rng.uniform(-0.1, 0.1)), 3),
                            style_seed=int(rng.integers(1 << 30)),
                            trunk_lean_deg=round(float(rng.uniform(1.0, 5.0)), 2))
        free = 1.25 * math.sqrt(h / 1.75) * (1.0 + 0.08 * float(rng.standard_normal()))
        for k in range(trials):
            v = float(np.clip(free * rng.uniform(0.8, 1.2), 0.6, 2.0))
            # cadence None: each walker's own (style-dependent) stride sets it, see generate
            plan.append(dict(subject=subj, speed_m_s=round(v, 3), cadence_steps_per_min=None,
                             seed=int(rng.integers(1 << 30))))
    return plan


def generate_item(item: dict, seconds: float, rate_hz: float, force_plates: bool):
    """(SynthResult, redraws) of a corpus_plan item; a walk that does not hold together is
    redrawn with the next seed (at most twice), and the redraw is recorded by the caller."""
    for retry in range(3):
        try:
            return generate(item["subject"], item["speed_m_s"], item["cadence_steps_per_min"],
                            seconds=seconds, rate_hz=rate_hz, seed=item["seed"] + retry,
                            force_plates=force_plates), retry
        except DataError:
            if retry == 2:
                raise


def generate_corpus(out_dir, subjects: int = 8, trials: int = 3, seed: int = 0, *,
                    force_plates: bool = True, seconds: float = 3.0,
                    rate_hz: float = 100.0) -> list[Path]:
    """Write a synthetic corpus as Vicon-like C3D files (mm, "SynthNN:" label prefix, events,
    optional force plates) plus `corpus.json` (per file: subject, height, mass, asymmetry,
    requested and achieved speed, cadence, seed). Returns the C3D paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths, index = [], []
    wall = time.perf_counter()
    for k, item in enumerate(corpus_plan(subjects, trials, seed)):
        subj = item["subject"]
        res, retry = generate_item(item, seconds, rate_hz, force_plates)
        n = sum(1 for e in index if e["subject"] == subj.name) + 1
        path = write_c3d(out / f"{subj.name}_walk{n:02d}.c3d", res.trial,
                         subject_prefix=subj.name, units="mm")
        paths.append(path)
        index.append(dict(file=path.name, subject=subj.name, height_m=subj.height_m,
                          mass_kg=subj.mass_kg, asymmetry=subj.asymmetry,
                          speed_requested_m_s=item["speed_m_s"],
                          speed_achieved_m_s=round(res.speed_m_s, 4),
                          stride_length_m=round(res.stride_length_m, 4),
                          cadence_steps_per_min=round(res.cadence_steps_per_min, 3),
                          seed=item["seed"] + retry, redrawn=retry,
                          frames=res.trial.num_frames, rate_hz=rate_hz,
                          force_plates=0 if res.trial.force_plates is None
                          else int(res.trial.force_plates.grf.shape[0])))
    meta = dict(generator="gaitdrake.data.synth", generator_digest=generator_digest(),
                subjects=subjects, trials_per_subject=trials,
                seed=seed, seconds=seconds, rate_hz=rate_hz, force_plates=force_plates, generation_s=round(time.perf_counter() - wall, 2),
                normative=normative()["source"], licence=normative()["licence"], files=index)
    (out / "corpus.json").write_text(json.dumps(meta, indent=1))
    return paths


def generator_digest() -> str:
    """SHA-256 (first 16 hex digits) of the generator's code and normative data: a cached corpus
    written by another version of the walker is stale."""
    here = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for f in (here / "synth.py", here / "synth_contact.py", NORMATIVE_PATH):
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def default_corpus(cache_dir=None) -> list[Trial]:
    """The embedded default corpus: 8 subjects x 2 trials x 3 s at 100 Hz, seed 0, as Trials.

    Deterministic. With cache_dir, the trials are also written there as C3D (via
    generate_corpus) and read back from it next time (through gaitdrake.io.mocap, like real data),
    unless the cache was written by another version of the generator (`generator_digest`), with
    other corpus settings, or has lost a file.
    """
    if cache_dir is not None:
        cache = Path(cache_dir)
        index = cache / "corpus.json"
        if index.is_file():
            meta = json.loads(index.read_text())
            key = tuple(meta.get(k) for k in ("subjects", "trials_per_subject", "seed", "seconds",
                                              "rate_hz", "force_plates", "generator_digest"))
            files = [cache / e["file"] for e in meta.get("files", [])]
            if key == (8, 2, 0, 3.0, 100.0, True, generator_digest()) and all(
                    f.is_file() for f in files):
                return [read_trial(cache / e["file"]) for e in meta["files"]]
        return [read_trial(p) for p in generate_corpus(cache, 8, 2, 0)]
    return [generate_item(item, 3.0, 100.0, True)[0].trial for item in corpus_plan(8, 2, 0)]

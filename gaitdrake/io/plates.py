"""Force platforms: C3D types 1-4 decoded into lab axes, and the one convention every reader
hands over: the force and free moment ON THE BODY (the ground reaction).

C3D conventions (C3D User Guide, FORCE_PLATFORM group): CORNERS are listed in the plate's
quadrant order (+x+y, -x+y, -x-y, +x-y) and so fix the plate axes in the lab, z pointing into the
plate (down). ORIGIN is the vector from the plate's measurement origin to the centre of its working
surface, in plate axes, so its z is negative for a floor plate; old AMTI calibration sheets gave
it positive, and a positive z is taken as the opposite vector (as ezc3d and BTK do), with a note.
- type 1: Fx Fy Fz, COP x y (plate axes, from the surface centre), free moment Mz;
- type 2: Fx Fy Fz Mx My Mz about the measurement origin (AMTI, Bertec);
- type 3: Kistler's 8 channels fx12 fx34 fy14 fy23 fz1 fz2 fz3 fz4, ORIGIN = (a, b, az0) the
  sensor offsets and the surface depth; forces and moments follow Kistler's formulae;
- type 4: type 2 after the 6x6 FORCE_PLATFORM:CAL_MATRIX (column-major, F = C @ channels).
The spec leaves the sign of the measured wrench (action on the plate or reaction on the subject)
to the system; Vicon Nexus, BTK and ezc3d read R_LP @ channels as the ground reaction on the
subject, which is how the channels are read here. Which way is up is only known once the reader
has found the lab's vertical (gaitdrake.io.mocap), so `to_model` then checks the sign against
gravity: the ground can only push, so a plate whose loaded vertical force points down holds the
force on the plate (decided by the sign of its vertical impulse over the loaded samples); its
force and free moment are reversed and the notes say so.

Samples whose |vertical force| is under MIN_COP_FORCE_N are unloaded: force and free moment 0,
COP NaN (`ForcePlates.loaded`).
"""
from __future__ import annotations

import numpy as np

from gaitdrake.errors import DataError
from gaitdrake.io.lab import LabPlates
from gaitdrake.io.records import ForcePlates

MIN_COP_FORCE_N = 20.0  # below this |Fz| the COP is numerically meaningless: unloaded
GRAVITY = 9.81
SUPPORTED_TYPES = (1, 2, 3, 4)
CHANNELS = {1: 6, 2: 6, 3: 8, 4: 6}
PLAUSIBLE_PEAK_BW = (0.3, 3.0)  # a plate's peak outside this for a person standing or walking: suspect


def plate_axes(corners: np.ndarray) -> np.ndarray:
    """corners: [4, 3] lab positions in quadrant order -> R_LP [3, 3] (columns = plate x, y, z)."""
    x = (corners[0] - corners[1]) + (corners[3] - corners[2])
    y = (corners[1] - corners[2]) + (corners[0] - corners[3])
    x = x / np.linalg.norm(x)
    z = np.cross(x, y)
    z /= np.linalg.norm(z)
    return np.column_stack([x, np.cross(z, x), z])


def kistler_wrench(ch: np.ndarray, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Type 3: ch [Ta, 8] (N) = fx12 fx34 fy14 fy23 fz1 fz2 fz3 fz4, origin (a, b, az0) (m) ->
    (F [Ta, 3] (N), M [Ta, 3] (N m) about the sensor plane's centre), plate axes."""
    a, b = origin[0], origin[1]
    fx12, fx34, fy14, fy23, fz1, fz2, fz3, fz4 = ch.T
    F = np.column_stack([fx12 + fx34, fy14 + fy23, fz1 + fz2 + fz3 + fz4])
    M = np.column_stack([b * (fz1 + fz2 - fz3 - fz4), a * (-fz1 + fz2 + fz3 - fz4),
                         b * (-fx12 + fx34) + a * (fy14 - fy23)])
    return F, M


def wrench_to_lab(F_P: np.ndarray, M_P: np.ndarray, corners: np.ndarray, origin: np.ndarray):
    """Plate wrench -> (force [Ta, 3] (N), COP [Ta, 3] (m), free moment [Ta, 3] (N m)), lab axes.

    F_P, M_P: [Ta, 3] force (N) and moment about the measurement origin (N m), plate axes;
    corners [4, 3] (m, lab); origin [3] (m, plate axes, measurement origin -> surface centre).
    The sign is the channels' (see the module docstring). Unloaded samples: 0, NaN COP, 0.
    """
    R = plate_axes(corners)
    Fx, Fy, Fz = F_P.T
    Mx, My, Mz = M_P.T
    oz = origin[2]
    ok = np.abs(Fz) >= MIN_COP_FORCE_N
    safe = np.where(ok, Fz, 1.0)
    # M = r x F + (0, 0, Tz) with r = (x, y, oz) on the working surface, solved for x, y, Tz.
    x = (oz * Fx - My) / safe
    y = (Mx + oz * Fy) / safe
    tz = np.where(ok, Mz - (x * Fy - y * Fx), 0.0)
    r_P = np.column_stack([x, y, np.full_like(x, oz)])
    cop = corners.mean(axis=0) - R @ origin + r_P @ R.T
    cop[~ok] = np.nan
    force = np.where(ok[:, None], F_P @ R.T, 0.0)
    return force, cop, np.outer(tz, R[:, 2])


def type1_to_lab(sig: np.ndarray, corners: np.ndarray, cop_scale: float):
    """Type 1: sig [Ta, 6] = Fx Fy Fz (N), COP x y (file length units, plate axes from the surface
    centre), Tz (N m) -> (force, COP, free moment) in lab axes as wrench_to_lab."""
    R = plate_axes(corners)
    ok = np.abs(sig[:, 2]) >= MIN_COP_FORCE_N
    r_P = np.column_stack([sig[:, 3:5] * cop_scale, np.zeros(len(sig))])
    cop = corners.mean(axis=0) + r_P @ R.T
    cop[~ok] = np.nan
    force = np.where(ok[:, None], sig[:, :3] @ R.T, 0.0)
    return force, cop, np.outer(np.where(ok, sig[:, 5], 0.0), R[:, 2])


def decode_plate(kind: int, sig: np.ndarray, corners: np.ndarray, origin: np.ndarray,
                 cal: np.ndarray | None, moment_scale: float, length_scale: float):
    """One plate's analog channels sig [Ta, 6 or 8] (physical units) -> (force, COP, free moment)
    in lab axes (N, m, N m). corners [4, 3] and origin [3] in metres; cal [6, 6] for type 4;
    moment_scale: the moment channels' unit -> N m; length_scale: the file's length unit -> m."""
    if kind == 1:
        return type1_to_lab(sig * [1, 1, 1, 1, 1, moment_scale], corners, length_scale)
    if kind == 3:
        F, M = kistler_wrench(sig, origin)
        return wrench_to_lab(F, M, corners, np.array([0.0, 0.0, origin[2]]))
    if kind == 4:
        if cal is None:
            raise DataError("type 4 needs FORCE_PLATFORM:CAL_MATRIX")
        sig = sig @ cal.T
    return wrench_to_lab(sig[:, :3], sig[:, 3:6] * moment_scale, corners, origin)


def orient_origin(origin: np.ndarray, plate: int, notes: list[str]) -> np.ndarray:
    """ORIGIN with z <= 0 (the surface above the measurement origin of a z-down plate)."""
    if origin[2] > 0:
        notes.append(f"FORCE_PLATFORM {plate}: ORIGIN z > 0, taken as the opposite vector "
                     "(older AMTI calibration convention)")
        return -origin
    return origin


def to_model(lp: LabPlates, R_ML: np.ndarray, belt_m_s: float | None, mass_kg: float | None,
             notes: list[str]) -> ForcePlates:
    """Lab plates -> ForcePlates in the model frame (Z up): force on the body, COP, vertical free
    moment; each plate's sign checked against gravity (see module docstring), the COP moved into
    the belt frame on a treadmill (x += v t). Appends what was done to `notes`."""
    grf = lp.grf @ R_ML.T
    cop = lp.cop @ R_ML.T
    free = (lp.free_moment @ R_ML.T)[..., 2]
    loaded = np.isfinite(cop).all(axis=2)
    upward = []
    for p in range(grf.shape[0]):
        if not loaded[p].any():
            notes.append(f"force plate {p + 1}: never loaded (|F| < {MIN_COP_FORCE_N:g} N throughout)")
            continue
        fz = grf[p, loaded[p], 2]
        if fz.sum() >= 0:  # the vertical impulse decides: robust to spikes and drift
            upward.append(str(p + 1))
        else:
            grf[p], free[p] = -grf[p], -free[p]
            notes.append(f"force plate {p + 1}: the channels hold the force on the plate (vertical "
                         f"force down to {fz.min():.0f} N on the body): force and free moment "
                         "reversed to the force on the body")
    if upward:
        notes.append(f"force plate(s) {', '.join(upward)}: read as the force on the body (loaded "
                     "vertical force upward, as gravity requires)")
    if belt_m_s is not None:
        cop[..., 0] += belt_m_s * (np.arange(cop.shape[1]) / lp.rate_hz)[None, :]
    out = ForcePlates(grf=grf, cop=cop, free_moment=free, rate_hz=lp.rate_hz)
    _check_body_weight(out, mass_kg, notes)
    return out


def peaks_bw(fp: ForcePlates, mass_kg: float | None) -> list[dict]:
    """Per plate: peak vertical force on the body (N) and in body weights (None without mass)."""
    out = []
    for p in range(fp.grf.shape[0]):
        peak = float(np.max(fp.grf[p, :, 2])) if fp.grf.shape[1] else 0.0
        out.append({"plate": p + 1, "peak_vertical_n": round(peak, 1),
                    "peak_vertical_bw": None if not mass_kg else round(peak / (mass_kg * GRAVITY), 3),
                    "loaded_s": round(float(fp.loaded[p].sum()) / fp.rate_hz, 3)})
    return out


def _check_body_weight(fp: ForcePlates, mass_kg: float | None, notes: list[str]) -> None:
    if not mass_kg:
        return
    lo, hi = PLAUSIBLE_PEAK_BW
    for d in peaks_bw(fp, mass_kg):
        bw = d["peak_vertical_bw"]
        if d["loaded_s"] > 0 and not lo <= bw <= hi:
            notes.append(f"force plate {d['plate']}: peak vertical force {bw:.2f} body weights "
                         f"({d['peak_vertical_n']:.0f} N for {mass_kg:g} kg) is outside {lo}-{hi}: "
                         "check the plate's scaling or the subject's mass")

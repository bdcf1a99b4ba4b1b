"""The tracked simulation's ground reaction against the measured force plates.

Both sides are the force on the body in the model frame (Z up, X forward, Y left): the rollout's
per-sphere contact forces (Rollout.contact_force [T, 8, 3], feet in FEET order, 4 spheres each;
step k applies over (t_k, t_k+1]) and the plates' ground reaction (ForcePlates.grf [P, N, 3],
sample 0 at the trial's first frame). Each simulated step is compared at the plate sample
nearest its end time t_k+1.

Feet are assigned to plates per step, as the audit does with its estimated forces: a loaded
simulated foot stands on a loaded plate when its centre of pressure is within FOOT_ON_PLATE_M of
the plate's (horizontally), or, when no foot is that close, the nearest loaded foot within
FOOT_NEAR_PLATE_M not already on another plate. Each loaded plate sample is compared with the
summed simulated force of the feet on it (zero if none), so steps off the plates do not count
and a simulated foot missing from a plate does.
"""
from __future__ import annotations

import numpy as np

from gaitdrake.io.records import ForcePlates, Rollout

LOADED_N = 20.0  # a plate sample or a simulated foot is loaded above this vertical force (N)
FOOT_ON_PLATE_M = 0.15  # under the ~0.18 m stance width
FOOT_NEAR_PLATE_M = 0.30
METHOD = ("per plate: each loaded plate sample against the summed simulated force of the feet "
          f"whose centre of pressure is within {FOOT_ON_PLATE_M} m of the plate's (else the "
          f"nearest free foot within {FOOT_NEAR_PLATE_M} m); steps off the plates not counted")


def simulated_feet(rollout: Rollout) -> tuple[np.ndarray, np.ndarray]:
    """Per foot (l, r) the simulated force on the body [T, 2, 3] (N) and centre of pressure
    [T, 2, 3] (m; the vertical-force-weighted mean of the spheres' contact points, NaN where the
    foot is unloaded)."""
    f = rollout.contact_force.reshape(-1, 2, 4, 3)
    p = np.nan_to_num(rollout.contact_point.reshape(-1, 2, 4, 3))
    force = f.sum(axis=2)
    wz = np.clip(f[..., 2], 0.0, None)
    total = wz.sum(axis=2)
    with np.errstate(invalid="ignore", divide="ignore"):
        cop = (wz[..., None] * p).sum(axis=2) / total[..., None]
    cop[total <= LOADED_N] = np.nan
    return force, cop


def _plates_at(plates: ForcePlates, t: np.ndarray):
    """Plate samples nearest the times t [T] (s): grf [P, T, 3], cop [P, T, 3], loaded [P, T]."""
    n = plates.grf.shape[1]
    idx = np.clip(np.rint(t * plates.rate_hz).astype(int), 0, n - 1)
    inside = (t * plates.rate_hz >= -0.5) & (t * plates.rate_hz <= n - 0.5)
    grf, cop = np.nan_to_num(plates.grf[:, idx]), plates.cop[:, idx]
    loaded = plates.loaded[:, idx] & (grf[..., 2] > LOADED_N) & inside[None]
    return grf, cop, loaded


def assign_feet(foot_force, foot_cop, plate_cop, plate_loaded) -> np.ndarray:
    """Which simulated feet stand on which plate: foot_force, foot_cop [T, 2, 3]; plate_cop
    [P, T, 3], plate_loaded [P, T] -> on [P, T, 2] bool (see the module docstring)."""
    foot_loaded = foot_force[..., 2] > LOADED_N  # [T, 2]
    fc = np.nan_to_num(foot_cop[..., :2], nan=1e9)
    pc = np.nan_to_num(plate_cop[..., :2], nan=-1e9)
    dist = np.linalg.norm(fc[None] - pc[:, :, None], axis=-1)  # [P, T, 2]
    on = (dist < FOOT_ON_PLATE_M) & foot_loaded[None] & plate_loaded[..., None]
    taken = on.any(axis=0)
    for p in range(on.shape[0]):
        far = np.where(foot_loaded & ~taken & (dist[p] < FOOT_NEAR_PLATE_M), dist[p], np.inf)
        pick = plate_loaded[p] & ~on[p].any(axis=1) & np.isfinite(far.min(axis=1))
        on[p, pick, np.argmin(far[pick], axis=1)] = True
        taken |= on[p]
    return on


def grf_vs_plates(rollout: Rollout, plates: ForcePlates, t0_s: float, weight_n: float) -> dict:
    """Simulated against measured ground reaction over the rollout's steps.

    rollout: the tracked Rollout (its frame 0 at time t0_s from the trial's first frame);
    plates: the trial's ForcePlates; weight_n: body weight (N) for the % BW figures.
    Returns {"method", "plates", "samples" (loaded plate samples compared), "unmatched_samples"
    (of those, samples no simulated foot stands on), "rmse_pct_bw" {x, y, z},
    "correlation" {x, y, z} (None when either side is constant), "measured_peak_vgrf_bw",
    "simulated_peak_vgrf_bw" (the feet on the plates)}; with no loaded sample, "samples" 0 and
    the figures None.
    """
    T = rollout.u.shape[0]
    t = t0_s + rollout.dt * np.arange(1, T + 1)
    grf, cop, loaded = _plates_at(plates, t)
    force, fcop = simulated_feet(rollout)
    on = assign_feet(force, fcop, cop, loaded)
    sim = (force[None] * on[..., None]).sum(axis=2)  # [P, T, 3]
    meas, est = grf[loaded], sim[loaded]  # [S, 3]
    out = {"method": METHOD, "plates": int(plates.grf.shape[0]), "samples": int(meas.shape[0]),
           "unmatched_samples": int((loaded & ~on.any(axis=2)).sum()),
           "rmse_pct_bw": None, "correlation": None,
           "measured_peak_vgrf_bw": None, "simulated_peak_vgrf_bw": None}
    if meas.shape[0] == 0:
        return out
    out["rmse_pct_bw"] = {ax: float(100.0 * np.sqrt(np.mean((est[:, c] - meas[:, c]) ** 2)) / weight_n)
                          for c, ax in enumerate("xyz")}
    out["correlation"] = {ax: (float(np.corrcoef(est[:, c], meas[:, c])[0, 1])
                               if est[:, c].std() * meas[:, c].std() > 1e-9 else None)
                          for c, ax in enumerate("xyz")}
    out["measured_peak_vgrf_bw"] = float(meas[:, 2].max() / weight_n)
    out["simulated_peak_vgrf_bw"] = float(est[:, 2].max() / weight_n)
    return out

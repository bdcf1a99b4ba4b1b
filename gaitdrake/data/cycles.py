"""Gait events and cycles, gap filling, resampling and marker velocities of a `Trial`.

Everything here works on Trials already in the model's world frame (Z up, X the walking
direction, metres, seconds): unit and axis conversion belongs to the readers (gaitdrake.io.mocap).

Event detection without recorded events follows Zeni, Richards & Higginson (2008, Gait Posture
27:710): foot strike is a maximum of the heel's forward position relative to the sacrum, foot off
a minimum of the toe's. Working relative to the pelvis makes it valid for treadmill trials too.
Extrema are refined to sub-frame times by a parabola through the three samples around them,
which matters for cadence: one frame at 100 Hz is ~1 % of a stride.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, replace

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.ndimage import binary_dilation
from scipy.signal import find_peaks, savgol_filter

from gaitdrake.errors import DataError
from gaitdrake.io.records import GaitEvent, Trial
from gaitdrake.io.markers import PELVIS_MARKERS

SIDES = ("l", "r")
# Strides shorter than this are not walking (cadence > 200 steps/min); used as the minimum
# distance between two same-side extrema.
MIN_STRIDE_S = 0.6
# Half-width of the window over which an extremum is refined (s), ~10 % of a stride.
FIT_HALF_WINDOW_S = 0.08


@dataclass(frozen=True)
class Cycle:
    """One stride: consecutive foot strikes of the same side.

    side "l"/"r"; start_s, end_s: the two foot strikes (s from the trial's first frame);
    foot_off_s: that side's foot off in between (s) or None; cadence_steps_per_min = 120 / stride
    time (two steps per stride); stride_length_m: horizontal travel of the side's heel between the
    strikes (m, pelvis travel when the heel is masked there); speed_m_s: horizontal pelvis travel /
    stride time (m/s); stance_fraction: (foot off − start) / stride time, or None.
    """

    side: str
    start_s: float
    end_s: float
    foot_off_s: float | None
    cadence_steps_per_min: float
    stride_length_m: float
    speed_m_s: float
    stance_fraction: float | None

    @property
    def duration_s(self) -> float:
        return self.end_s - self.start_s


def _name(trial: Trial) -> str:
    return trial.source or trial.subject or "trial"


def _marker(trial: Trial, name: str) -> np.ndarray:
    """[T, 3] positions (m) of one marker, NaN where masked."""
    if name not in trial.marker_names:
        raise DataError(f"{_name(trial)}: marker {name} is missing")
    p = trial.p_WM[:, trial.marker_names.index(name)].copy()
    p[~trial.mask[:, trial.marker_names.index(name)]] = np.nan
    return p


def _sacrum(trial: Trial) -> np.ndarray:
    """[T, 3] mean of the available pelvis markers (m), NaN where none is visible."""
    names = [n for n in PELVIS_MARKERS if n in trial.marker_names]
    if not names:
        raise DataError(f"{_name(trial)}: no pelvis marker (LASI/RASI/LPSI/RPSI) to detect events")
    stack = np.stack([_marker(trial, n) for n in names])
    with np.errstate(invalid="ignore"), _quiet_nanmean():
        return np.nanmean(stack, axis=0)


class _quiet_nanmean:
    """Silence numpy's 'Mean of empty slice' warning: all-NaN frames stay NaN on purpose."""

    def __enter__(self):
        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc):
        self._w.__exit__(*exc)


def _fill_nan_linear(y: np.ndarray) -> np.ndarray:
    """[T] -> [T] with NaNs linearly interpolated (constant beyond the ends); all-NaN stays NaN."""
    ok = np.isfinite(y)
    if ok.all() or not ok.any():
        return y.copy()
    t = np.arange(len(y))
    return np.interp(t, t[ok], y[ok])


def _extrema_times(y: np.ndarray, valid: np.ndarray, rate_hz: float, *, maxima: bool) -> list[float]:
    """Sub-frame times (s) of the prominent maxima (or minima) of y [T] where `valid` [T]."""
    s = _fill_nan_linear(y)
    if not np.isfinite(s).any():
        return []
    win = max(5, int(round(0.05 * rate_hz)) | 1)
    if win < len(s):
        s = savgol_filter(s, win, 2)  # light smoothing against marker noise, keeps peak timing
    s = s if maxima else -s
    lo, hi = np.nanpercentile(s[valid], [5, 95]) if valid.any() else (0.0, 0.0)
    peaks, _ = find_peaks(s, distance=max(1, int(MIN_STRIDE_S * rate_hz)),
                          prominence=0.3 * max(hi - lo, 1e-9))
    half = max(2, int(round(FIT_HALF_WINDOW_S * rate_hz)))
    raw = _fill_nan_linear(y) if maxima else -_fill_nan_linear(y)
    out = []
    for k in peaks:
        # an extremum inside or beside a gap is not trusted: it may be an interpolation artefact
        if not valid[max(k - 1, 0):k + 2].all():
            continue
        # Zeni's extrema are flat: a least-squares parabola over a wide window locates the
        # vertex far better than the three samples around the peak when markers are noisy
        a, b = max(k - half, 0), min(k + half + 1, len(raw))
        ok = valid[a:b]
        if ok.sum() < 5:
            continue
        tt = (np.arange(a, b) - k)[ok]
        c2, c1, _ = np.polyfit(tt, raw[a:b][ok], 2)  # measured samples only, not gap fill
        off = -c1 / (2 * c2) if c2 < 0 else 0.0
        out.append((k + float(np.clip(off, -half, half))) / rate_hz)
    return out


def detect_events(trial: Trial) -> tuple[GaitEvent, ...]:
    """Gait events of `trial`: its recorded events if any, else from heel/toe kinematics (Zeni 2008).

    Needs LHEE/RHEE (strikes), LTOE/RTOE (offs) and at least one pelvis marker. Returns events
    sorted by time (s from the first frame).
    """
    if trial.events:
        return tuple(sorted(trial.events, key=lambda e: e.time_s))
    sacrum = _sacrum(trial)
    events = []
    for side in SIDES:
        prefix = side.upper()
        heel = _marker(trial, f"{prefix}HEE")
        toe = _marker(trial, f"{prefix}TOE")
        dh = heel[:, 0] - sacrum[:, 0]
        dt_ = toe[:, 0] - sacrum[:, 0]
        for t in _extrema_times(dh, np.isfinite(dh), trial.rate_hz, maxima=True):
            events.append(GaitEvent(side, "foot_strike", t))
        for t in _extrema_times(dt_, np.isfinite(dt_), trial.rate_hz, maxima=False):
            events.append(GaitEvent(side, "foot_off", t))
    return tuple(sorted(events, key=lambda e: e.time_s))


def _at(y: np.ndarray, t: float, rate_hz: float) -> np.ndarray:
    """Linear interpolation of y [T, 3] at time t (s); NaN if either neighbour is NaN."""
    x = t * rate_hz
    k = int(np.clip(math.floor(x), 0, len(y) - 2))
    w = x - k
    return (1 - w) * y[k] + w * y[k + 1]


def detect_cycles(trial: Trial) -> list[Cycle]:
    """Strides of `trial` (both sides, sorted by start time) with their spatiotemporal figures.

    A stride runs between consecutive same-side foot strikes (detect_events). Needs a pelvis
    marker for speed; stride length uses the side's heel marker (LHEE/RHEE) when visible at both
    strikes, else the pelvis travel.
    """
    events = detect_events(trial)
    sacrum = _sacrum(trial)
    cycles = []
    for side in SIDES:
        strikes = sorted(e.time_s for e in events if e.side == side and e.kind == "foot_strike")
        offs = sorted(e.time_s for e in events if e.side == side and e.kind == "foot_off")
        heel_name = f"{side.upper()}HEE"
        heel = _marker(trial, heel_name) if heel_name in trial.marker_names else None
        for t0, t1 in zip(strikes[:-1], strikes[1:]):
            T = t1 - t0
            if T <= 0:
                continue
            inside = [t for t in offs if t0 < t < t1]
            off = inside[0] if inside else None
            pelvis = _at(sacrum, t1, trial.rate_hz) - _at(sacrum, t0, trial.rate_hz)
            speed = float(np.hypot(pelvis[0], pelvis[1]) / T)
            length = math.nan
            if heel is not None:
                d = _at(heel, t1, trial.rate_hz) - _at(heel, t0, trial.rate_hz)
                length = float(np.hypot(d[0], d[1]))
            if not math.isfinite(length):
                length = speed * T
            cycles.append(Cycle(side=side, start_s=float(t0), end_s=float(t1), foot_off_s=off,
                                cadence_steps_per_min=120.0 / T, stride_length_m=length,
                                speed_m_s=speed,
                                stance_fraction=None if off is None else (off - t0) / T))
    return sorted(cycles, key=lambda c: c.start_s)


def _runs(bad: np.ndarray) -> list[tuple[int, int]]:
    """[(start, stop)) index ranges of the True runs of a 1-D bool array."""
    d = np.diff(np.concatenate([[0], bad.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def fill_gaps(trial: Trial, max_gap_s: float = 0.1) -> Trial:
    """Interpolate interior gaps of at most `max_gap_s` (s) by a cubic spline per marker and axis.

    Filled frames become valid in `mask` and True in `interpolated`; longer gaps and gaps at the
    ends of the trial (no data on one side to interpolate from) stay masked. `notes` report how
    many gaps and frames were filled and left, per marker.
    """
    if max_gap_s < 0:
        raise ValueError(f"max_gap_s={max_gap_s} must be >= 0")
    T, M = trial.mask.shape
    p = trial.p_WM.copy()
    mask = trial.mask.copy()
    interp = (np.zeros_like(mask) if trial.interpolated is None else trial.interpolated.copy())
    max_frames = int(math.floor(max_gap_s * trial.rate_hz + 1e-9))
    filled, left = {}, {}
    for j, name in enumerate(trial.marker_names):
        good = trial.mask[:, j]
        if not good.any():
            left[name] = (1, T)
            continue
        t_good = np.flatnonzero(good)
        spline = None
        for a, b in _runs(~good):
            n = b - a
            if a == 0 or b == T or n > max_frames:
                cnt = left.get(name, (0, 0))
                left[name] = (cnt[0] + 1, cnt[1] + n)
                continue
            if spline is None:
                spline = CubicSpline(t_good, trial.p_WM[t_good, j], axis=0) if len(t_good) >= 4 else None
            ts = np.arange(a, b)
            if spline is not None:
                p[a:b, j] = spline(ts)
            else:  # too few samples for a cubic: linear between the gap's neighbours
                w = ((ts - (a - 1)) / (n + 1))[:, None]
                p[a:b, j] = (1 - w) * trial.p_WM[a - 1, j] + w * trial.p_WM[b, j]
            mask[a:b, j] = True
            interp[a:b, j] = True
            cnt = filled.get(name, (0, 0))
            filled[name] = (cnt[0] + 1, cnt[1] + n)
    notes = list(trial.notes)
    if filled:
        g = sum(v[0] for v in filled.values()); f = sum(v[1] for v in filled.values())
        detail = ", ".join(f"{k} {v[0]}/{v[1]}" for k, v in filled.items())
        notes.append(f"fill_gaps: interpolated {g} gap(s), {f} frame(s) (cubic, <= {max_gap_s} s);"
                     f" marker gaps/frames: {detail}")
    if left:
        g = sum(v[0] for v in left.values()); f = sum(v[1] for v in left.values())
        detail = ", ".join(f"{k} {v[0]}/{v[1]}" for k, v in left.items())
        notes.append(f"fill_gaps: left {g} gap(s), {f} frame(s) masked (longer than {max_gap_s} s"
                     f" or at the trial's ends); marker gaps/frames: {detail}")
    p[~mask] = np.nan
    return replace(trial, p_WM=p, mask=mask, interpolated=interp, notes=tuple(notes))


def resample(trial: Trial, dt: float) -> Trial:
    """Resample markers to the time step dt (s), from t = 0 to the last frame.

    Positions: cubic spline within each valid run (linear for runs of < 4 frames). A new sample
    is valid only when both original frames around it are valid, and interpolated when either is.
    Events and force plates keep their own times/rates.
    """
    if not dt > 0:
        raise ValueError(f"dt={dt} s must be positive")
    T, M = trial.mask.shape
    t_new = np.arange(0.0, trial.duration_s + 1e-9, dt)
    x = t_new * trial.rate_hz  # in original frames
    k0 = np.clip(np.floor(x + 1e-9).astype(int), 0, T - 1)
    k1 = np.clip(k0 + (x - k0 > 1e-9), 0, T - 1)
    interp_old = np.zeros_like(trial.mask) if trial.interpolated is None else trial.interpolated
    mask = trial.mask[k0] & trial.mask[k1]
    interp = (interp_old[k0] | interp_old[k1]) & mask
    p = np.full((len(t_new), M, 3), np.nan)
    for j in range(M):
        for a, b in _runs(trial.mask[:, j]):
            sel = (x >= a - 1e-9) & (x <= b - 1 + 1e-9)
            if not sel.any():
                continue
            ts = np.arange(a, b)
            if b - a >= 4:
                p[sel, j] = CubicSpline(ts, trial.p_WM[a:b, j], axis=0)(x[sel])
            elif b - a >= 2:
                for ax in range(3):
                    p[sel, j, ax] = np.interp(x[sel], ts, trial.p_WM[a:b, j, ax])
            else:
                p[sel, j] = trial.p_WM[a, j]
    p[~mask] = np.nan
    note = f"resample: {trial.rate_hz:g} Hz -> {1.0 / dt:g} Hz ({T} -> {len(t_new)} frames)"
    return replace(trial, p_WM=p, mask=mask, interpolated=interp, rate_hz=1.0 / dt,
                   notes=trial.notes + (note,))


def marker_velocities(p_WM: np.ndarray, mask: np.ndarray, dt: float, *, window_s: float = 0.05,
                      polyorder: int = 3) -> np.ndarray:
    """Marker velocities by a Savitzky-Golay differentiator.

    p_WM: [T, M, 3] marker positions (m); mask: [T, M] bool validity; dt: frame step (s);
    window_s: window length (s, rounded to an odd frame count >= polyorder + 2).
    Returns [T, M, 3] velocities (m/s), NaN wherever the window touches a masked frame.
    """
    T, M = mask.shape
    win = int(round(window_s / dt)) | 1
    win = max(win, (polyorder + 2) | 1)
    if win > T:
        win = T if T % 2 else T - 1
    v = np.full((T, M, 3), np.nan)
    if win < polyorder + 2:
        return v  # too few frames for any smoothing differentiator
    half = win // 2
    for j in range(M):
        good = mask[:, j] & np.isfinite(p_WM[:, j]).all(axis=1)
        if not good.any():
            continue
        y = np.stack([_fill_nan_linear(np.where(good, p_WM[:, j, a], np.nan)) for a in range(3)], axis=1)
        d = savgol_filter(y, win, polyorder, deriv=1, delta=dt, axis=0, mode="interp")
        bad = binary_dilation(~good, structure=np.ones(2 * half + 1, bool)) if half else ~good
        # the edge frames are fitted on the first/last whole window, not a centred one
        if not good[:win].all():
            bad[:half] = True
        if not good[T - win:].all():
            bad[T - half:] = True
        d[bad] = np.nan
        v[:, j] = d
    return v

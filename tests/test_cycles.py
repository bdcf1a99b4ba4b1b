"""Gait events, cycles, gap filling, resampling and velocities against analytic truths."""
import math
from dataclasses import replace

import numpy as np
import pytest

from gaitdrake.data import cycles as C
from gaitdrake.errors import DataError
from gaitdrake.io.records import GaitEvent, Trial
from gaitdrake.body.skeleton import MARKERS


def analytic_trial(*, f_stride=0.9, speed=1.2, rate=100.0, seconds=5.0, amp=0.3, seed=0,
                   noise=0.0, progress=True):
    """Markers whose heel/toe oscillate about the pelvis with known extrema.

    Heel x − pelvis x = amp cos(2π f (t − t_strike)): maxima (foot strikes) at
    t_strike + k/f; toe lags by 0.6 cycle so its minima (foot off) are at t_strike + (k + 0.1)/f.
    Left is half a cycle after right. Returns (trial, strike times per side).
    """
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * rate) + 1) / rate
    T, M = len(t), len(MARKERS)
    p = np.zeros((T, M, 3))
    pelvis_x = speed * t if progress else np.zeros_like(t)
    base = {n: rng.normal(0, 0.1, 3) for n in MARKERS}
    strikes = {"r": 0.23, "l": 0.23 + 0.5 / f_stride}
    for j, n in enumerate(MARKERS):
        p[:, j] = base[n]
        p[:, j, 0] += pelvis_x
        p[:, j, 2] += 1.0
        side = n[0].lower()
        if n[1:] in ("HEE", "TOE"):
            ph = 2 * np.pi * f_stride * (t - strikes[side])
            if n.endswith("HEE"):
                p[:, j, 0] += amp * np.cos(ph)
            else:
                p[:, j, 0] += amp * np.cos(ph - 2 * np.pi * 0.6)
    p += rng.normal(0, noise, p.shape)
    trial = Trial(marker_names=MARKERS, p_WM=p, mask=np.ones((T, M), bool), rate_hz=rate,
                  subject="s1", source="analytic")
    truth = {s: [t0 + k / f_stride for k in range(-1, 10) if 0.05 < t0 + k / f_stride < seconds - 0.05]
             for s, t0 in strikes.items()}
    return trial, truth


def test_events_from_kinematics_match_known_strikes_subframe():
    trial, truth = analytic_trial(noise=0.001)
    ev = C.detect_events(trial)
    for side in "lr":
        got = [e.time_s for e in ev if e.side == side and e.kind == "foot_strike"]
        assert len(got) == len(truth[side])
        assert np.max(np.abs(np.array(got) - truth[side])) < 0.003  # well under a frame (10 ms)
        offs = [e.time_s for e in ev if e.side == side and e.kind == "foot_off"]
        assert offs and all(any(abs(o - (s + 0.1 / 0.9)) < 0.005 for s in truth[side]) for o in offs)


@pytest.mark.parametrize("f_stride", [0.8, 0.93, 1.1])
def test_cycle_cadence_within_one_percent(f_stride):
    trial, _ = analytic_trial(f_stride=f_stride, noise=0.001, seed=3)
    cyc = C.detect_cycles(trial)
    assert len(cyc) >= 4
    true_cadence = 120.0 * f_stride
    for c in cyc:
        assert abs(c.cadence_steps_per_min - true_cadence) / true_cadence < 0.01
        assert abs(c.speed_m_s - 1.2) < 0.02
        assert abs(c.stride_length_m - 1.2 / f_stride) < 0.02
        assert abs(c.stance_fraction - 0.1) < 0.01


def test_treadmill_trial_cycles_found_relative_to_pelvis():
    trial, _ = analytic_trial(progress=False, noise=0.001)
    cyc = C.detect_cycles(trial)
    assert len(cyc) >= 4 and all(c.speed_m_s < 0.02 for c in cyc)
    assert all(abs(c.cadence_steps_per_min - 108.0) < 1.08 for c in cyc)


def test_recorded_events_take_precedence():
    trial, _ = analytic_trial()
    ev = (GaitEvent("r", "foot_strike", 0.5), GaitEvent("r", "foot_off", 0.9),
          GaitEvent("r", "foot_strike", 1.5))
    cyc = C.detect_cycles(replace(trial, events=ev))
    assert len(cyc) == 1
    c = cyc[0]
    assert (c.side, c.start_s, c.end_s) == ("r", 0.5, 1.5)
    assert math.isclose(c.cadence_steps_per_min, 120.0) and math.isclose(c.stance_fraction, 0.4)


def test_missing_heel_is_a_data_error_naming_it():
    trial, _ = analytic_trial()
    keep = [i for i, n in enumerate(MARKERS) if n != "LHEE"]
    t2 = Trial(marker_names=tuple(MARKERS[i] for i in keep), p_WM=trial.p_WM[:, keep],
               mask=trial.mask[:, keep], rate_hz=100.0, source="nohee.c3d")
    with pytest.raises(DataError, match="nohee.c3d.*LHEE"):
        C.detect_events(t2)


def gappy_trial():
    rate = 100.0
    t = np.arange(200) / rate
    p = np.zeros((200, 2, 3))
    p[:, 0, 0] = np.sin(2 * np.pi * 1.0 * t)  # smooth: a cubic must recover it closely
    p[:, 1, 2] = t
    mask = np.ones((200, 2), bool)
    mask[50:58, 0] = False      # 8 frames = 0.08 s: filled
    mask[100:125, 0] = False    # 25 frames: stays masked
    mask[:3, 1] = False         # at the start: cannot be interpolated
    truth = p.copy()
    p = p.copy()
    p[~mask] = np.nan
    return Trial(marker_names=("LASI", "RASI"), p_WM=p, mask=mask, rate_hz=rate, source="gappy"), truth


def test_fill_gaps_interpolates_short_flags_and_reports():
    trial, truth = gappy_trial()
    out = C.fill_gaps(trial, 0.1)
    assert out.mask[50:58, 0].all() and out.interpolated[50:58, 0].all()
    assert np.max(np.abs(out.p_WM[50:58, 0] - truth[50:58, 0])) < 2e-3
    assert not out.mask[100:125, 0].any() and np.isnan(out.p_WM[100:125, 0]).all()
    assert not out.mask[:3, 1].any()
    assert out.interpolated.sum() == 8
    text = " ".join(out.notes)
    assert "interpolated 1 gap(s), 8 frame(s)" in text and "left 2 gap(s), 28 frame(s)" in text


def test_resample_to_sim_step_keeps_values_and_is_conservative():
    trial, truth = gappy_trial()
    out = C.resample(C.fill_gaps(trial), 0.005)
    assert out.rate_hz == 200.0 and out.num_frames == 2 * 199 + 1
    t = out.times()
    ok = out.mask[:, 0]
    assert np.max(np.abs(out.p_WM[ok, 0, 0] - np.sin(2 * np.pi * t[ok]))) < 1e-3
    # the long gap [100, 125) at 100 Hz is [200, 250) at 200 Hz; the samples between 99 and 100
    # (199) and between 124 and 125 (249) straddle it and must be masked as well
    assert not out.mask[199:250, 0].any() and out.mask[198, 0] and out.mask[250, 0]
    assert out.interpolated[100:116, 0].all()


def test_velocities_match_analytic_and_are_nan_near_gaps():
    rate = 200.0
    t = np.arange(400) / rate
    p = np.zeros((400, 1, 3))
    p[:, 0, 0] = 0.1 * np.sin(2 * np.pi * 1.5 * t)
    mask = np.ones((400, 1), bool)
    mask[200:210] = False
    v = C.marker_velocities(p, mask, 1 / rate)
    truth = 0.1 * 2 * np.pi * 1.5 * np.cos(2 * np.pi * 1.5 * t)
    ok = np.isfinite(v[:, 0, 0])
    assert np.max(np.abs(v[ok, 0, 0] - truth[ok])) < 1e-3
    half = 5  # 0.05 s window at 200 Hz = 11 frames
    assert np.isnan(v[200 - half:210 + half, 0, 0]).all()
    assert ok[:200 - half].all() and ok[210 + half:].all()

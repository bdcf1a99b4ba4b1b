"""Tracking on real recordings (../shared/data/real/): the cycle chosen inside one analysed IK
segment and on the plates, a short real track that uses only the trial's measured markers, and
the simulated-against-plate GRF comparison against hand-built references.

The full-cycle track of a real trial is a measurement (`gaitdrake track FILE --cycles 1`), not a
test: it takes minutes.
"""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from gaitdrake.body.skeleton import GRAVITY, MARKERS
from gaitdrake.cli.main import main
from gaitdrake.data.cycles import resample
from gaitdrake.errors import DataError
from gaitdrake.io.mocap import read_trial
from gaitdrake.io.records import ForcePlates, Rollout, Trial
from gaitdrake.track.plates import grf_vs_plates
from gaitdrake.track.shooting import TrackConfig, cycle_frames, track_trial

from real_data import REAL

PIG = REAL / "PiG_Motion-FlatFoot-Full.c3d"
ISB = REAL / "2014001_C5_01.c3d"
pytestmark = pytest.mark.skipif(not (PIG.is_file() and ISB.is_file()),
                                reason="the shared real recordings are not present")


def _cut(trial: Trial, first: int, stop: int) -> Trial:
    """Frames first..stop-1 of a trial as a trial of its own (plates cut to match, no events)."""
    fp = trial.force_plates
    a = int(round(first / trial.rate_hz * fp.rate_hz))
    b = int(round(stop / trial.rate_hz * fp.rate_hz))
    plates = ForcePlates(grf=fp.grf[:, a:b], cop=fp.cop[:, a:b],
                         free_moment=fp.free_moment[:, a:b], rate_hz=fp.rate_hz)
    sl = slice(first, stop)
    return dataclasses.replace(
        trial, p_WM=trial.p_WM[sl], mask=trial.mask[sl], events=(), force_plates=plates,
        interpolated=None if trial.interpolated is None else trial.interpolated[sl])


def test_cycle_chosen_on_the_plates_and_inside_a_segment():
    trial = resample(read_trial(PIG), 0.005)
    (first, last), seg = cycle_frames(trial, 1)
    fp = trial.force_plates
    on = fp.loaded.any(axis=0)[np.rint(np.arange(first, last + 1) * 0.005 * fp.rate_hz).astype(int)]
    assert seg == (0, trial.num_frames)
    assert on.mean() > 0.5, "the PiG trial's plates are loaded during its second right stride"
    # a gap through that stride moves the choice to a stride inside the second segment
    (f2, l2), seg2 = cycle_frames(trial, 1, [(0, first + 20), (first + 40, trial.num_frames)])
    assert seg2 == (first + 40, trial.num_frames) and f2 >= first + 40 and l2 < trial.num_frames
    with pytest.raises(DataError, match="no run of 1 gait cycle.*inside one analysed IK segment"):
        cycle_frames(trial, 1, [(first + 20, first + 150)])


def test_short_real_track_uses_only_measured_markers():
    """A few windows of the ISB trial (4 model markers missing, one marker masked for a while):
    runs, fits only the trial's measured markers, finite figures, GRF compared with the plates."""
    trial = _cut(read_trial(ISB), 10, 40)
    assert set(MARKERS) - set(trial.marker_names) == {"LTHI", "RTHI", "LTIB", "RTIB"}
    mask = trial.mask.copy()
    j = trial.marker_names.index("LTOE")
    mask[10:20, j] = False
    trial = dataclasses.replace(trial, mask=mask, p_WM=np.where(mask[..., None], trial.p_WM, np.nan))
    config = TrackConfig(iterations=2, window=20, overlap=10, refine_iterations=1)
    result = track_trial(trial, config=config)
    ro = result.rollout
    assert ro.marker_names == trial.marker_names
    assert math.isfinite(result.marker_rmse_m) and 0.0 < result.marker_rmse_m < 0.5
    assert np.isfinite(ro.x).all() and np.isfinite(ro.markers).all()
    # the masked stretch is not data: every resampled frame within it is NaN in `measured`
    t = ro.times() + ro.meta["t0_s"]
    inside = (t > 10 / trial.rate_hz + 1e-9) & (t < 19 / trial.rate_hz - 1e-9)
    assert inside.sum() >= 10 and np.isnan(ro.measured[inside, j]).all()
    assert np.isfinite(ro.measured[~inside][:, j]).any()
    g = grf_vs_plates(ro, trial.force_plates, ro.meta["t0_s"], ro.mass_kg * GRAVITY)
    assert g["samples"] > 0
    assert all(math.isfinite(v) for v in g["rmse_pct_bw"].values())
    lo, hi = 1.0, 1.6  # a walking stance's peak (body weights), with room for the 2.2 m/s trial
    assert lo < g["measured_peak_vgrf_bw"] < hi


def _rollout(force: np.ndarray, point: np.ndarray, dt: float) -> Rollout:
    T = force.shape[0]
    return Rollout(x=np.zeros((T + 1, 42)), u=np.zeros((T, 15)), contact_force=force,
                   contact_point=point, markers=np.zeros((T + 1, 0, 3)), dt=dt)


def test_track_on_the_calibrated_subject(tmp_path, capsys):
    """`gaitdrake track --subject`: one real PiG cycle on the body `gaitdrake calibrate` fitted
    to the subject's static trial. Even a short fit (2 LM iterations a window, 1 refinement
    step) reaches 1.25 cm here, against 4.4 cm for the full preset on the height-and-mass body
    (docs/results.md); the bound leaves room for other CPUs' rounding."""
    subject = tmp_path / "subject.toml"
    assert main(["calibrate", str(PIG), "--static", str(REAL / "PiG_Calibration-FlatFoot-Full.c3d"),
                 "--out", str(subject)]) == 0
    capsys.readouterr()
    assert main(["track", str(PIG), "--subject", str(subject), "--cycles", "1", "--single-start",
                 "--iterations", "2", "--refine-iterations", "1", "--polish-iterations", "0",
                 "--out", str(tmp_path / "tracked"), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["preset"] == "own-body" and info["markers_missing"] == []
    assert info["marker_rmse_cm"] < 2.0
    assert info["grf_vs_plates"]["samples"] > 0


def test_grf_vs_plates_against_references():
    """Feet on plates by COP: a foot on a plate matches it exactly; a foot off every plate and a
    plate sample no foot stands on are handled as documented."""
    dt, T, rate = 0.01, 40, 100.0
    force, point = np.zeros((T, 8, 3)), np.full((T, 8, 3), np.nan)
    fz_l = 400.0 + 100.0 * np.sin(np.linspace(0, 3, T))
    force[:, :4, 2] = fz_l[:, None] / 4  # left foot: 4 spheres sharing its load
    point[:, :4] = [0.5, 0.1, 0.0]
    force[:, 4:, 2] = 200.0 / 4  # right foot loaded but off every plate
    point[:, 4:] = [2.0, -0.1, 0.0]
    n = T + 1  # plate samples at the rollout rate, sample k + 1 = the end of step k
    grf, cop = np.zeros((2, n, 3)), np.full((2, n, 3), np.nan)
    grf[0, 1:, 2] = fz_l
    cop[0, 1:] = [0.52, 0.1, 0.0]  # within 0.15 m of the left foot's COP
    grf[1, 1:21, 2] = 300.0  # a plate loaded with no simulated foot on it: the error counts
    cop[1, 1:21] = [1.0, 0.0, 0.0]
    plates = ForcePlates(grf=grf, cop=cop, free_moment=np.zeros((2, n)), rate_hz=rate)
    g = grf_vs_plates(_rollout(force, point, dt), plates, 0.0, 1000.0)
    assert g["samples"] == T + 20 and g["unmatched_samples"] == 20
    expect = 100.0 * math.sqrt(20 * 300.0 ** 2 / (T + 20)) / 1000.0
    assert g["rmse_pct_bw"]["z"] == pytest.approx(expect, rel=1e-9)
    assert g["measured_peak_vgrf_bw"] == pytest.approx(fz_l.max() / 1000.0, rel=1e-9)
    # without the unmatched plate: exact agreement, correlation 1
    plates1 = ForcePlates(grf=grf[:1], cop=cop[:1], free_moment=np.zeros((1, n)), rate_hz=rate)
    g1 = grf_vs_plates(_rollout(force, point, dt), plates1, 0.0, 1000.0)
    assert g1["samples"] == T and g1["unmatched_samples"] == 0
    assert g1["rmse_pct_bw"]["z"] == pytest.approx(0.0, abs=1e-9)
    assert g1["correlation"]["z"] == pytest.approx(1.0, abs=1e-9)
    assert g1["correlation"]["x"] is None  # no horizontal force on either side

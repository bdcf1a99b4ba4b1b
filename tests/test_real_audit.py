"""`gaitdrake audit --json` and `gaitdrake view` end to end on every real recording.

The recordings (README in the folder: sources and licences) are found at
`<repo>/../shared/data/real` or at $GAITDRAKE_REAL_DATA; without the folder the module is skipped.
Each file's audit is checked against figures a biomechanist can verify by hand:

- IK marker RMSE finite and below MAX_IK_RMSE_CM. The model's markers are not calibrated to the
  subject yet (issue #25: generic places scaled by height), which leaves 3-5 cm on these files;
  one marker on the wrong segment (~30 cm off) alone adds about 30/sqrt(20) = 6.7 cm, so a bound
  of 6 cm still catches a wrong mapping or a lost track.
- IK converged on at least MIN_CONVERGED_PCT of the analysed frames, and the analysed segments
  cover the file (these recordings have no long gaps).
- Walking trials with plates: the measured peak vertical GRF of a plate between 1.0 and 1.5 body
  weights (healthy walking, slow to fast), the estimated-vs-measured comparison present and the
  estimated vertical force following the measured one (correlation above MIN_VGRF_CORRELATION).
  Standing trials: the plates together carry one body weight.
"""
import contextlib
import io
import json
from dataclasses import replace
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from gaitdrake.cli.main import main
from gaitdrake.io.c3d import write_c3d
from gaitdrake.io.mocap import read_trial
from gaitdrake.viz.recording import read_recording

from real_data import REAL
if not REAL.is_dir():
    pytest.skip(f"no real recordings at {REAL} (set GAITDRAKE_REAL_DATA to the folder of "
                "../shared/data/real)", allow_module_level=True)

MAX_IK_RMSE_CM = 6.0
MIN_CONVERGED_PCT = 90.0
MIN_VGRF_CORRELATION = 0.5
WALK_PEAK_BW = (1.0, 1.5)  # peak vertical force of one walking stance, body weights
# file -> (force plates in the trial, walking (False: standing))
EXPECTED = {
    "PiG_Motion-FlatFoot-Full.c3d": (2, True),
    "PiG_Calibration-FlatFoot-Full.c3d": (2, False),
    "2014001_C5_01.c3d": (2, True),
    "subject01_walk1.trc": (2, True),  # the belts' forces, from subject01_walk1_grf.mot beside it
    "subject01_static.trc": (0, False),
}
FILES = sorted(p.name for p in REAL.iterdir() if p.suffix.lower() in (".c3d", ".trc"))


def _audit(path: Path) -> dict:
    """`gaitdrake audit --json PATH` in this process: exit 0 and its one result."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(["audit", "--json", str(path)])
    assert code == 0, f"gaitdrake audit {path.name} exited {code}"
    (result,) = json.loads(out.getvalue())
    return result


@lru_cache(maxsize=None)
def audited(name: str) -> dict:
    """The audit of one real file (run once per file)."""
    return _audit(REAL / name)


def test_every_real_file_has_expectations():
    assert set(FILES) == set(EXPECTED), "add the new or missing recordings to EXPECTED"


@pytest.mark.parametrize("name", FILES)
def test_ik_tracks_the_markers(name):
    m = audited(name)
    assert np.isfinite(m["ik_marker_rmse_cm"]) and 0 < m["ik_marker_rmse_cm"] < MAX_IK_RMSE_CM
    assert m["ik_converged_pct"] >= MIN_CONVERGED_PCT
    assert m["frames_analysed_pct"] == 100.0
    assert sum(s["frames"] for s in m["segments"]) == m["num_frames"] == m["frames_in_file"]
    for key in ("penetration_max_mm", "floating_max_mm", "residual_force_peak_n"):
        assert np.isfinite(m[key]) and m[key] >= 0


@pytest.mark.parametrize("name", FILES)
def test_force_plates_compared(name):
    plates, walking = EXPECTED[name]
    m = audited(name)
    g = m["grf_vs_plates"]
    if plates == 0:
        assert g is None and m["measured_peak_vgrf_bw"] is None
        return
    assert g is not None and g["plates"] == plates
    assert "reason" not in g, g.get("reason")
    assert g["samples"] > 0 and set(g["rmse_pct_bw"]) == {"x", "y", "z"}
    peaks = g["plate_peak_vgrf_bw"]
    assert m["measured_peak_vgrf_bw"] == max(peaks)
    if walking:
        assert WALK_PEAK_BW[0] <= m["measured_peak_vgrf_bw"] <= WALK_PEAK_BW[1]
        assert g["correlation"]["z"] > MIN_VGRF_CORRELATION
    else:  # quiet standing on two plates: each foot about half the body weight
        assert sum(peaks) == pytest.approx(1.0, abs=0.15)


@pytest.mark.parametrize("name", FILES)
def test_view_records_every_frame(name, tmp_path):
    out = tmp_path / "view.rrd"
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["view", str(REAL / name), "--out", str(out)]) == 0
    trial = read_trial(REAL / name)
    entity = f"world/{Path(name).stem}/markers/measured"
    ents = read_recording(out)
    assert len(ents[entity].times["sim_time"]) == trial.num_frames
    assert (f"world/{Path(name).stem}/force_plates/plate_0" in ents) == (trial.force_plates is not None)


def test_sacr_trial_with_gaps_at_the_start_and_in_the_middle(tmp_path):
    """The Plug-in-Gait walk rewritten as a lab would record it with SACR instead of LPSI/RPSI,
    only RASI visible for the first 0.2 s and no marker at all for 0.3 s mid-trial: audit starts
    where the pelvis is seen, restarts after the gap, reports both segments, and fits as well as
    on the full file."""
    src = read_trial(REAL / "PiG_Motion-FlatFoot-Full.c3d")
    names = list(src.marker_names)
    psis = [names.index("LPSI"), names.index("RPSI")]
    keep = [i for i in range(len(names)) if i not in psis]
    sacr = src.p_WM[:, psis].mean(axis=1, keepdims=True)
    p = np.concatenate([src.p_WM[:, keep], sacr], axis=1)
    labels = tuple(names[i] for i in keep) + ("SACR",)
    mask = np.isfinite(p).all(axis=2)
    mask[:20, [labels.index("LASI"), labels.index("SACR")]] = False
    mask[150:180] = False
    p[~mask] = np.nan
    trial = replace(src, marker_names=labels, p_WM=p, mask=mask, interpolated=None, notes=())
    path = write_c3d(tmp_path / "sacr_gaps.c3d", trial)
    full, m = audited("PiG_Motion-FlatFoot-Full.c3d"), _audit(path)
    assert [(s["start_s"], s["stop_s"]) for s in m["segments"]] == [(0.2, 1.49), (1.8, 3.14)]
    assert m["num_frames"] == 130 + 135 and m["frames_in_file"] == 315
    assert m["ik_marker_rmse_cm"] < full["ik_marker_rmse_cm"] + 0.5
    assert m["ik_converged_pct"] >= MIN_CONVERGED_PCT
    assert "LPSI" not in m["ik_markers_missing"]  # derived from SACR by the reader
    assert WALK_PEAK_BW[0] <= m["measured_peak_vgrf_bw"] <= WALK_PEAK_BW[1]
    assert "rmse_pct_bw" in m["grf_vs_plates"]


"""Readers, writers, frames, mapping and treadmill conversion (gaitdrake.mocap, .c3d, .trc, .lencioni).

Reference trials are a compass-like gait made with the skeleton's own marker FK: the stance
ankle is held fixed in the world, so the stance foot really is stationary (what the treadmill
estimate relies on) and foot strikes are known exactly.
"""
from __future__ import annotations

import numpy as np
import pytest

from gaitdrake import mocap
from gaitdrake.errors import DataError
from gaitdrake.records import ForcePlates, GaitEvent, Trial
from gaitdrake.skeleton import MARKERS, MarkerKinematics

STEP_S = 0.55
RATE = 100.0


def compass_walk(skeleton, frames: int = 300, rate: float = RATE, amp: float = 0.35):
    """-> (p_WM [T, 20, 3] (m), events): straight stance leg pivoting over a fixed ankle, the swing
    knee flexing for clearance; one step every STEP_S s, no double support."""
    mk = MarkerKinematics(skeleton)
    L = skeleton.layout
    q0 = skeleton.standing_q(0.0)
    ank = {"l": MARKERS.index("LANK"), "r": MARKERS.index("RANK")}
    out = np.empty((frames, len(MARKERS), 3))
    events, stance, anchor = [], None, None
    for k in range(frames):
        t = k / rate
        n, phi = divmod(t / STEP_S, 1.0)
        st = "l" if int(n) % 2 == 0 else "r"
        sw = "r" if st == "l" else "l"
        th = amp * np.cos(np.pi * phi)
        q = q0.copy()
        q[L.q_index(f"hip_flexion_{st}")] = th
        q[L.q_index(f"ankle_dorsiflexion_{st}")] = -th
        q[L.q_index(f"hip_flexion_{sw}")] = -th
        q[L.q_index(f"knee_flexion_{sw}")] = 0.6 * np.sin(np.pi * phi)
        q[L.q_index(f"ankle_dorsiflexion_{sw}")] = th
        p = mk.positions(q)
        if anchor is None:
            anchor = p[ank[st]].copy()
        elif st != stance:
            anchor = out[k - 1, ank[st]].copy()  # the new stance foot stays where it landed
            events += [GaitEvent(st, "foot_strike", t), GaitEvent(sw, "foot_off", t)]
        stance = st
        out[k] = p + (anchor - p[ank[st]])
    return out, tuple(events)


@pytest.fixture(scope="module")
def walk(skeleton):
    return compass_walk(skeleton)


def make_trial(p, events=(), mask=None, **kw) -> Trial:
    mask = np.isfinite(p).all(axis=2) if mask is None else mask
    p = np.where(mask[..., None], p, np.nan)
    return Trial(marker_names=kw.pop("names", MARKERS), p_WM=p, mask=mask, rate_hz=kw.pop("rate", RATE),
                 events=tuple(events), **kw)


def test_c3d_round_trip_mm_prefix_gaps_events(tmp_path, walk):
    p, events = walk
    mask = np.ones(p.shape[:2], bool)
    mask[40:55, MARKERS.index("RPSI")] = False
    mask[200:, MARKERS.index("LTOE")] = False
    tr = make_trial(p, events, mask, height_m=1.68, mass_kg=61.5, subject="Ann")
    f = mocap.write_c3d(tmp_path / "a.c3d", tr, subject_prefix="Ann", first_frame=251)

    import ezc3d  # what is in the file: mm, prefixed labels, zeros + residual -1 at gaps
    c = ezc3d.c3d(str(f))
    assert c["parameters"]["POINT"]["UNITS"]["value"] == ["mm"]
    assert c["parameters"]["POINT"]["LABELS"]["value"][0] == "Ann:LASI"
    raw = c["data"]["points"]
    j = MARKERS.index("LASI")
    np.testing.assert_allclose(raw[:3, j, 7], p[7, j] * 1000.0, atol=1e-3)
    assert c["data"]["meta_points"]["residuals"][0, MARKERS.index("RPSI"), 45] == -1

    back = mocap.read_trial(f)
    assert back.marker_names == MARKERS
    np.testing.assert_array_equal(back.mask, mask)
    np.testing.assert_allclose(back.p_WM[mask], p[mask], atol=1e-6)  # float32 mm storage
    assert np.isnan(back.p_WM[~mask]).all()
    assert back.height_m == pytest.approx(1.68) and back.mass_kg == pytest.approx(61.5)
    assert back.subject == "Ann"
    assert [(e.side, e.kind) for e in back.events] == [(e.side, e.kind) for e in events]
    np.testing.assert_allclose([e.time_s for e in back.events], [e.time_s for e in events], atol=1e-5)
    assert any("RPSI 15" in n and "LTOE 100" in n for n in back.notes)
    assert any("from mm" in n for n in back.notes)


def test_c3d_metres_file_reads_identically(tmp_path, walk):
    p, _ = walk
    tr = make_trial(p)
    a = mocap.read_trial(mocap.write_c3d(tmp_path / "mm.c3d", tr, units="mm"))
    b = mocap.read_trial(mocap.write_c3d(tmp_path / "m.c3d", tr, units="m"))
    np.testing.assert_allclose(a.p_WM, b.p_WM, atol=1e-6)
    np.testing.assert_allclose(b.p_WM, p, atol=1e-6)
    assert any("already m" in n for n in b.notes)

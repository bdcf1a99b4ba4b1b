"""IK against known truths: joint angles that generated synthetic markers (exact, masked, noisy,
gaps at the start and in the middle, a subset of the model's markers), joint limits, analytic
derivatives of a sinusoid, the RPY kinematic map, and bad inputs."""
import numpy as np
import pytest

from gaitdrake.errors import DataError
from gaitdrake.body.ik import find_segments, solve_ik, trial_ik
from gaitdrake.io.records import Trial
from gaitdrake.body.skeleton import MARKERS, MarkerKinematics


def motion(sk, T=30, rate=100.0, seed=0):
    """A known q [T, 21]: every joint swinging inside its limits, pelvis turning and walking."""
    L = sk.layout
    rng = np.random.default_rng(seed)
    t = np.arange(T) / rate
    q = np.tile(sk.standing_q(), (T, 1))
    lo, hi = sk.joint_lower, sk.joint_upper
    centre = lo + (hi - lo) * rng.uniform(0.35, 0.65, 15)
    amp = 0.2 * (hi - lo) * rng.uniform(0.5, 1.0, 15)
    q[:, L.joint_q] = centre + amp * np.sin(2 * np.pi * 1.0 * t[:, None] + rng.uniform(0, 2 * np.pi, 15))
    q[:, L.base_rpy_q] += np.array([0.05, 0.1, 0.4]) * np.sin(2 * np.pi * t)[:, None]
    q[:, L.base_xyz_q[0]] += 1.2 * t
    return q


def markers_of(sk, q):
    kin = MarkerKinematics(sk)
    return np.stack([kin.positions(qk) for qk in q])


def test_recovers_known_joint_angles(skeleton):
    L = skeleton.layout
    q = motion(skeleton)
    p = markers_of(skeleton, q)
    r = solve_ik(p, np.ones(p.shape[:2], bool), 100.0, skeleton, smooth_hz=None)
    assert r.marker_rmse_m <= 1e-3
    assert np.degrees(np.abs(r.q_raw - q)[:, L.joint_q]).max() < 0.1
    assert np.abs(r.q_raw - q)[:, L.base_xyz_q].max() < 1e-4
    assert r.converged.all()


def test_masked_and_noisy_markers(skeleton):
    L = skeleton.layout
    q = motion(skeleton, seed=1)
    p = markers_of(skeleton, q)
    mask = np.ones(p.shape[:2], bool)
    mask[10:20, MARKERS.index("CLAV")] = False
    mask[5:15, MARKERS.index("LTHI")] = False
    p[~mask] = np.nan
    r = solve_ik(p, mask, 100.0, skeleton, smooth_hz=None)
    assert r.marker_rmse_m <= 1e-3
    assert np.degrees(np.abs(r.q_raw - q)[:, L.joint_q]).max() < 0.5
    # 2 mm noise per axis: 3-D error RMS 2√3 mm, of which a least-squares fit of 21 coordinates
    # to ~58 coordinates absorbs a fraction ≈ 21/58 of the variance (expected ≈ 2.8 mm)
    noisy = p + np.random.default_rng(2).normal(scale=0.002, size=p.shape)
    r = solve_ik(noisy, mask, 100.0, skeleton, smooth_hz=None)
    assert 0.002 < r.marker_rmse_m < 0.002 * np.sqrt(3)
    assert np.degrees(np.abs(r.q_raw - q)[:, L.joint_q]).mean() < 2.0


def test_joint_limits_are_respected(skeleton):
    L = skeleton.layout
    q = np.tile(skeleton.standing_q(), (5, 1))
    knee = L.q_index("knee_flexion_r")
    lower = skeleton.joint_lower[list(L.joint_q).index(knee)]
    q[:, knee] = lower - np.radians(10.0)  # markers of a knee 10° hyperextended past the limit
    p = markers_of(skeleton, q)
    r = solve_ik(p, np.ones(p.shape[:2], bool), 100.0, skeleton, smooth_hz=None)
    assert (r.q_raw[:, L.joint_q] >= skeleton.joint_lower - 1e-9).all()
    assert r.q_raw[:, knee] == pytest.approx(lower, abs=1e-6)
    assert r.marker_rmse_m > 1e-3  # the limit costs marker error


def test_derivatives_and_kinematic_map(skeleton):
    L = skeleton.layout
    rate, T = 100.0, 50
    t = np.arange(T) / rate
    q = np.tile(skeleton.standing_q(), (T, 1))
    knee = L.q_index("knee_flexion_l")
    yaw = L.base_rpy_q[2]
    q[:, knee] = 0.5 + 0.3 * np.sin(2 * np.pi * t)
    q[:, yaw] = 0.2 * np.sin(2 * np.pi * t)
    p = markers_of(skeleton, q)
    r = solve_ik(p, np.ones(p.shape[:2], bool), rate, skeleton, smooth_hz=10.0)
    inner = slice(8, T - 8)  # away from the filter's edge transients
    w = 2 * np.pi
    np.testing.assert_allclose(r.qdot[inner, knee], 0.3 * w * np.cos(w * t[inner]), atol=0.02)
    np.testing.assert_allclose(r.qddot[inner, knee], -0.3 * w**2 * np.sin(w * t[inner]), atol=0.3)
    # revolute joints: v = q̇; pure yaw of a level pelvis: ω_z = yaw rate
    np.testing.assert_allclose(r.v[:, L.v_index("knee_flexion_l")], r.qdot[:, knee], atol=1e-12)
    np.testing.assert_allclose(r.v[inner, L.base_w_v[2]], 0.2 * w * np.cos(w * t[inner]), atol=0.02)


def test_trial_ik_and_bad_inputs(skeleton):
    q = motion(skeleton, T=5)
    p = markers_of(skeleton, q)
    trial = Trial(marker_names=MARKERS, p_WM=p, mask=np.ones(p.shape[:2], bool), rate_hz=100.0,
                  height_m=1.75, mass_kg=75.0, source="synthetic.c3d")
    assert trial_ik(trial, skeleton, smooth_hz=None).marker_rmse_m < 1e-3
    ones = np.ones(p.shape[:2], bool)
    with pytest.raises(DataError, match=r"p_WM must be \[T, M, 3\]"):
        solve_ik(p[..., :2], ones, 100.0, skeleton)
    with pytest.raises(DataError, match="marker names"):
        solve_ik(p, ones, 100.0, skeleton, marker_names=MARKERS[:3])
    two = np.zeros_like(ones)
    two[:, [MARKERS.index(m) for m in ("LASI", "RASI")]] = True  # 2 markers cannot place a body
    with pytest.raises(DataError, match="no run of at least 0.1 s .* 3 model markers visible"):
        solve_ik(p, two, 100.0, skeleton)
    late = ones.copy()
    late[:-2, :] = False  # visible only in the last 2 of 5 frames: too short to analyse
    with pytest.raises(DataError, match="no run of at least"):
        solve_ik(p, late, 100.0, skeleton)
    with pytest.raises(DataError, match="none of the data's markers"):
        solve_ik(p, ones, 100.0, skeleton, marker_names=tuple(f"X{i}" for i in range(len(MARKERS))))
    with pytest.raises(DataError, match="unknown marker"):
        solve_ik(p, ones, 100.0, skeleton, weights={"NOSE": 2.0})


def test_marker_weights(skeleton):
    L = skeleton.layout
    q = motion(skeleton, T=8, seed=3)
    p = markers_of(skeleton, q)
    p[:, MARKERS.index("C7")] += [0.05, 0.0, 0.0]  # a 5 cm misplaced marker
    ones = np.ones(p.shape[:2], bool)
    biased = solve_ik(p, ones, 100.0, skeleton, smooth_hz=None)
    ignored = solve_ik(p, ones, 100.0, skeleton, smooth_hz=None, weights={"C7": 0.0})
    err = lambda r: np.degrees(np.abs(r.q_raw - q)[:, L.joint_q]).max()
    assert err(ignored) < 0.1 and ignored.marker_rmse_m < 1e-3
    assert err(biased) > 1.0  # the misplaced marker drags the trunk


def test_find_segments():
    ok = np.ones(100, bool)
    assert find_segments(ok, 100.0) == ((0, 100),)
    ok[:7] = False  # a late start
    ok[40:45] = False  # 5 frames = 0.05 s: bridged
    ok[60:80] = False  # 20 frames = 0.2 s: splits
    ok[95:97] = False  # bridged; the trial ends on an ok frame
    assert find_segments(ok, 100.0) == ((7, 60), (80, 100))
    ok[80:92] = False  # what is left after the long gap (8 frames < 0.1 s) is too short
    assert find_segments(ok, 100.0) == ((7, 60),)
    assert find_segments(np.zeros(10, bool), 100.0) == ()
    assert find_segments(np.ones(4, bool), 100.0) == ((0, 4),)  # a short trial is one segment


def test_gaps_at_the_start_and_in_the_middle(skeleton):
    """Pelvis markers missing at the start (1 of 4 visible) and every marker missing for 0.2 s:
    IK starts where 3 pelvis markers are seen, restarts after the gap, and recovers the truth
    in both segments; frames outside them are NaN."""
    L = skeleton.layout
    q = motion(skeleton, T=60, seed=4)
    p = markers_of(skeleton, q)
    mask = np.ones(p.shape[:2], bool)
    mask[:12, [MARKERS.index(m) for m in ("LASI", "RASI", "LPSI")]] = False
    mask[30:50] = False
    p[~mask] = np.nan
    r = solve_ik(p, mask, 100.0, skeleton, smooth_hz=None)
    assert r.segments == ((12, 30), (50, 60))
    assert np.isnan(r.q_raw[:12]).all() and np.isnan(r.q[30:50]).all()
    assert not r.converged[:12].any() and np.isnan(r.per_frame_rmse_m[30:50]).all()
    seen = r.analysed
    assert seen.sum() == 28
    assert r.marker_rmse_m <= 1e-3
    assert np.degrees(np.abs(r.q_raw - q)[seen][:, L.joint_q]).max() < 0.1
    assert np.abs(r.q_raw - q)[seen][:, L.base_xyz_q].max() < 1e-4
    smooth = solve_ik(p, mask, 100.0, skeleton, smooth_hz=10.0)  # filtered segment by segment
    assert np.isfinite(smooth.vdot[seen]).all() and np.isnan(smooth.vdot[~seen]).all()


def test_subset_of_model_markers(skeleton):
    """A trial without the PSIS markers, C7 and the left toe (absent columns) and with RTIB in no
    frame: IK uses what is there, starting from a rigid fit of the visible markers."""
    L = skeleton.layout
    q = motion(skeleton, T=20, seed=5)
    p = markers_of(skeleton, q)
    keep = [i for i, m in enumerate(MARKERS) if m not in ("LPSI", "RPSI", "C7", "LTOE")]
    names = tuple(MARKERS[i] for i in keep)
    sub = p[:, keep]
    mask = np.ones(sub.shape[:2], bool)
    mask[:, names.index("RTIB")] = False
    sub[~mask] = np.nan
    r = solve_ik(sub, mask, 100.0, skeleton, marker_names=names, smooth_hz=None)
    assert r.segments == ((0, 20),)
    assert r.marker_names == names
    assert r.marker_rmse_m <= 1e-3
    # the observed chain is recovered; toe (LTOE gone) and shank rotation are unobservable
    legs = [L.q_index(f"{j}_{s}") for j in ("hip_flexion", "knee_flexion") for s in "lr"]
    assert np.degrees(np.abs(r.q_raw - q)[:, legs]).max() < 0.5
    assert np.abs(r.q_raw - q)[:, L.base_xyz_q].max() < 5e-3

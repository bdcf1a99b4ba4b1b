"""Tracking (gaitdrake.track): recovering markers our own simulator produced, and clear errors.

The known truth is a rollout of the physics itself: a PD-driven squat-and-lift motion from the
standing pose, torques well inside the limits, so an exact fit exists (zero marker error).
"""
import dataclasses
import importlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff

from gaitdrake.body import scaling
from gaitdrake.body.skeleton import MARKERS
from gaitdrake.cli.main import main
from gaitdrake.errors import ConfigError, DataError
from gaitdrake.io.records import Rollout, Trial
from gaitdrake.physics.bridge import Physics
from gaitdrake.track import shooting as TR
from gaitdrake.track.gauss_newton import WindowProblem
from gaitdrake.track.objective import Scaler
from gaitdrake.track.presets import preset_starts, track_best

STEPS = 20


@pytest.fixture(scope="module")
def physics():
    with Physics(workers=0) as p:
        yield p


def pd_motion(physics, steps: int) -> Rollout:
    """Simulated truth: joint PD (kp 1500) toward a smooth ramp of left hip and knee flexion."""
    sk = physics.skeleton
    L = sk.layout
    x = sk.standing_x()
    q_ref0 = x[L.joint_q]
    knee, hip = (list(L.joint_q).index(L.q_index(n)) for n in ("knee_flexion_l", "hip_flexion_l"))
    us = []
    with torch.no_grad():
        for k in range(steps):
            s = 0.5 - 0.5 * np.cos(np.pi * min(1.0, k / 20))
            target = q_ref0.copy()
            target[knee] += 0.3 * s
            target[hip] += 0.2 * s
            u = np.clip(1500 * (target - x[L.joint_q]), -sk.torque_limit, sk.torque_limit)
            x = physics.step(torch.from_numpy(x[None]), torch.from_numpy(u[None]))[0].numpy()
            us.append(u)
    return physics.simulate(sk.standing_x()[None], np.array(us)[None])[0]


@pytest.fixture(scope="module")
def truth(physics):
    ro = pd_motion(physics, STEPS)
    assert np.abs(ro.u / physics.skeleton.torque_limit).max() < 0.6  # tanh can reach it
    assert np.abs(ro.markers - ro.markers[0]).max() > 0.03  # it really moves (> 3 cm)
    return ro


def perturbed_guess(truth, scale=0.02, seed=0):
    rng = np.random.default_rng(seed)
    x_guess = truth.x.copy()
    x_guess[0, :21] += rng.uniform(-scale, scale, 21)
    x_guess[0, 21:] += rng.uniform(-10 * scale, 10 * scale, 21)
    return x_guess


def test_recovers_own_rollout_from_perturbed_start(physics, truth):
    """Perturbed initial state (q ±2 cm/rad, v ±0.2) and torques without the PD warm start
    (kp = 0 leaves only the damping feed-forward): the fit must still reach ≤ 2 mm."""
    x_guess = perturbed_guess(truth)
    config = TR.TrackConfig(fit_scaling=False, kp=0.0, iterations=20, window=STEPS, overlap=0)
    mask = np.ones(truth.markers.shape[:2], bool)
    res = TR.track_markers(truth.markers, mask, MARKERS, physics=physics, config=config,
                           x_ik=x_guess)
    assert res.initial_rmse_m > 0.01  # the start is genuinely off (> 1 cm)
    assert res.marker_rmse_m <= 2e-3
    ro = res.rollout
    assert ro.x.shape == truth.x.shape and ro.u.shape == truth.u.shape
    assert np.all(np.abs(ro.u) <= physics.skeleton.torque_limit)
    np.testing.assert_array_equal(ro.measured, truth.markers)
    # the reported RMSE is the distance between the returned markers and the data
    d = np.linalg.norm(ro.markers - truth.markers, axis=2)
    assert res.marker_rmse_m == pytest.approx(np.sqrt((d ** 2).mean()), rel=1e-12)
    # the returned trajectory is the physics' own simulation of the returned s0 and torques
    again = physics.simulate(ro.x[:1], ro.u[None])[0]
    np.testing.assert_allclose(again.x, ro.x, atol=1e-12)
    # the start state was moved only within its bounds around the guess
    dq = np.abs(ro.x[0, :21] - x_guess[0, :21])
    assert dq.max() <= config.s0_q_bound + 1e-12


def test_gauss_newton_jacobian_matches_finite_differences(physics, truth):
    """∂r/∂θ of the Levenberg-Marquardt residuals (markers through the step Jacobians, scaling,
    regularisers, joint limits, s0 prior) against central differences of the double rollout."""
    W = 3
    sk = physics.skeleton
    config = TR.TrackConfig(w_power=1e-2, w_s0=1.0)
    x0 = truth.x[0].copy()
    x0[sk.layout.q_index("knee_flexion_l")] = sk.joint_lower[6] + 0.01  # near a limit
    meas = truth.markers[:W + 1] + 0.003
    mask = np.ones(meas.shape[:2], bool)
    mask[2, 4] = False
    ctx = (None, tuple(torch.from_numpy(a) for a in
                       (truth.markers[W + 1:], truth.x[W + 1:, sk.layout.base_xyz_q],
                        truth.markers[W + 1:], np.ones(truth.markers[W + 1:].shape[:2], bool))))

    def problem(scaler):
        return WindowProblem(physics, config, x0, meas, mask, np.arange(20), scaler, ctx, True,
                             np.full(15, 3.0))

    def central_differences(R, theta, eps=1e-6):
        cols = []
        for i in range(R.P):
            e = np.zeros(R.P)
            e[i] = eps
            cols.append((R.residuals(R.simulate(theta + e), theta + e)[0]
                         - R.residuals(R.simulate(theta - e), theta - e)[0]) / (2 * eps))
        return np.stack(cols, axis=1)

    R = problem(Scaler(True))
    theta = np.random.default_rng(1).normal(0.0, 0.3, R.P)
    X, S = R.sensitivities(theta)
    r, J = R.residuals(X, theta, S)
    Xd = R.simulate(theta)
    np.testing.assert_allclose(Xd, X, atol=1e-12)
    np.testing.assert_allclose(R.residuals(Xd, theta)[0], r, atol=1e-14)
    Jfd = central_differences(R, theta)
    # scaling is held fixed inside the linearisation (variable projection), so compare the
    # marker rows only with it disabled; every other block must match as is
    n_marker = 3 * int(mask[R.rows].sum())
    np.testing.assert_allclose(J[n_marker:], Jfd[n_marker:], atol=1e-6 * np.abs(Jfd).max())
    R = problem(Scaler(False))
    _, J1 = R.residuals(X, theta, S)
    Jfd = central_differences(R, theta)
    np.testing.assert_allclose(J1, Jfd, atol=1e-6 * np.abs(Jfd).max())


def test_default_pipeline_ik_warm_start_windows_and_scaling(physics, truth):
    """IK initial guess + PD warm start + scaling inside the loss, over two windows with a seam."""
    config = TR.TrackConfig(iterations=15, window=10, overlap=4)
    mask = np.ones(truth.markers.shape[:2], bool)
    mask[5:8, MARKERS.index("LTOE")] = False  # a gap: masked frames must not count
    p = np.where(mask[..., None], truth.markers, np.nan)
    res = TR.track_markers(p, mask, MARKERS, physics=physics, config=config)
    assert len(res.history) == 2  # 20 steps in windows of 10
    assert res.marker_rmse_m <= 2e-3
    assert res.marker_rmse_m <= res.initial_rmse_m
    alpha, beta, gamma = res.scaling
    np.testing.assert_allclose(alpha, 1.0, atol=0.05)  # the truth has no scaling
    assert np.isnan(res.rollout.measured[5:8, MARKERS.index("LTOE")]).all()


def test_marker_subset_in_file_order(physics, truth):
    """A trial with fewer markers, in its own order, is matched by name."""
    names = ("RTOE", "LASI", "RASI", "LPSI", "RPSI", "LKNE", "RKNE", "LANK", "RANK", "LTOE")
    idx = [MARKERS.index(n) for n in names]
    p = truth.markers[:11, idx]
    mask = np.ones(p.shape[:2], bool)
    config = TR.TrackConfig(fit_scaling=False, iterations=0, refine_iterations=0)
    res = TR.track_markers(p, mask, names, physics=physics, config=config, x_ik=truth.x[:11])
    # from the true state, the PD warm start stays close but is not the truth
    assert res.rollout.marker_names == names
    np.testing.assert_allclose(res.rollout.markers[0], p[0], atol=1e-9)
    assert res.marker_rmse_m < 0.01
    # lead-in and look-ahead frames are tracked but neither returned nor scored
    part = TR.track_markers(p, mask, names, physics=physics, config=config, x_ik=truth.x[:11],
                            skip=3, keep=5)
    assert part.rollout.x.shape[0] == 6 and part.rollout.u.shape[0] == 5
    np.testing.assert_array_equal(part.rollout.measured, p[3:9])
    np.testing.assert_allclose(part.rollout.x, res.rollout.x[3:9], atol=1e-12)
    with pytest.raises(DataError, match="nothing to return"):
        TR.track_markers(p, mask, names, physics=physics, config=config, x_ik=truth.x[:11],
                         skip=10)


@pytest.mark.parametrize("case, message", [
    ("empty", "at least 2 frames"),
    ("all_masked", "every marker is masked"),
    ("bad_shape", r"\[T, M, 3\]"),
    ("mask_shape", "mask shape"),
    ("unknown", "not on the model"),
    ("nonfinite", "non-finite position of measured marker LKNE at frame 3"),
    ("few_first", "first frame has 5 measured markers"),
])
def test_bad_input_is_a_clear_data_error(physics, truth, case, message):
    p = truth.markers[:6].copy()
    mask = np.ones(p.shape[:2], bool)
    names = MARKERS
    if case == "empty":
        p, mask = p[:0], mask[:0]
    elif case == "all_masked":
        mask[:] = False
    elif case == "bad_shape":
        p = p[..., :2]
    elif case == "mask_shape":
        mask = mask[:, :3]
    elif case == "unknown":
        names = MARKERS[:-1] + ("ELBOW",)
    elif case == "nonfinite":
        p[3, MARKERS.index("LKNE"), 1] = np.inf
    elif case == "few_first":
        mask[0, 5:] = False
    with pytest.raises(DataError, match=message):
        TR.track_markers(p, mask, names, physics=physics, config=TR.TrackConfig(iterations=1))


def test_config_is_validated():
    with pytest.raises(ConfigError, match="window >= 1"):
        TR.TrackConfig(window=0)
    with pytest.raises(ConfigError, match="w_torque"):
        TR.TrackConfig(w_torque=-1.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        TR.TrackConfig().iterations = 3


def test_track_trial_empty_trial(physics):
    empty = Trial(marker_names=MARKERS, p_WM=np.zeros((0, 20, 3)), mask=np.zeros((0, 20), bool),
                  rate_hz=200.0, source="empty.c3d")
    with pytest.raises(DataError, match="empty.c3d: no frames"):
        TR.track_trial(empty, physics=physics)


def test_cli_tracks_a_rollout_file_and_rejects_bad_input(physics, truth, tmp_path, capsys):
    short = Rollout(x=truth.x[:11], u=truth.u[:10], contact_force=truth.contact_force[:10],
                    contact_point=truth.contact_point[:10], markers=truth.markers[:11],
                    dt=truth.dt, marker_names=MARKERS)
    src = short.save(tmp_path / "truth.npz")
    out = tmp_path / "out"
    rc = main(["track", str(src), "--out", str(out), "--json", "--iterations", "3",
               "--no-scaling"])
    assert rc == 0
    info = json.loads(capsys.readouterr().out)
    assert set(info) >= {"marker_rmse_cm", "cycles", "seconds", "converged"}
    assert json.loads((out / "track.json").read_text()) == info
    tracked = Rollout.load(out / "tracked.npz")
    np.testing.assert_allclose(tracked.measured, short.markers)
    d = np.linalg.norm(tracked.markers - short.markers, axis=2)
    assert info["marker_rmse_cm"] == pytest.approx(100 * np.sqrt((d ** 2).mean()), rel=1e-9)
    assert info["marker_rmse_cm"] < 1.0
    assert (out / "tracked.rrd").stat().st_size > 0
    # the scaling fitted only to the result, and a short refinement: the options reach the run
    rc = main(["track", str(src), "--out", str(tmp_path / "out2"), "--json", "--iterations", "2",
               "--scaling-after", "--refine-iterations", "2", "--polish-iterations", "1"])
    assert rc == 0
    info2 = json.loads(capsys.readouterr().out)
    assert info["preset"] == info2["preset"] == "own-body"  # the rollout records its body
    assert info2["marker_rmse_cm"] < 1.0 and set(info2["scaling"]) == {"alpha", "beta", "gamma"}
    assert info2["scaling"] != {"alpha": [1.0] * 3, "beta": [1.0] * 3, "gamma": [0.0] * 3}

    assert main(["track", str(tmp_path / "missing.c3d"), "--out", str(out)]) == 2
    assert "missing.c3d: no such file" in capsys.readouterr().err
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    assert main(["track", str(tmp_path / "junk.npz"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "junk.npz" in err and "Traceback" not in err


def test_scaling_fitted_after_the_optimisation(physics, truth):
    """scaling_in_loss=False: the optimiser sees raw markers (its torques differ from the joint
    fit's), and the returned markers, scaling and RMSE are those of a scaling fitted to the
    returned trajectory."""
    p = truth.markers + np.array([0.004, -0.003, 0.002])  # an offset the scaling can absorb
    mask = np.ones(p.shape[:2], bool)
    base = TR.TrackConfig(iterations=3, window=10, overlap=0, refine_iterations=2)
    joint = TR.track_markers(p, mask, MARKERS, physics=physics, config=base, x_ik=truth.x)
    after = TR.track_markers(p, mask, MARKERS, physics=physics, x_ik=truth.x,
                             config=dataclasses.replace(base, scaling_in_loss=False))
    assert np.abs(after.rollout.u - joint.rollout.u).max() > 1e-6
    ro = after.rollout
    raw = physics.markers(torch.from_numpy(ro.x[:, :21]))
    fb = torch.from_numpy(ro.x[:, physics.skeleton.layout.base_xyz_q])
    abg = scaling.fit(raw[None], fb[None], torch.from_numpy(p)[None], torch.from_numpy(mask)[None])
    for got, want in zip(after.scaling, abg):
        np.testing.assert_allclose(got, want[0].numpy(), atol=1e-9)
    np.testing.assert_allclose(ro.markers, scaling.apply(raw[None], fb[None], *abg)[0].numpy(),
                               atol=1e-12)
    d = np.linalg.norm(ro.markers - p, axis=2)
    assert after.marker_rmse_m == pytest.approx(np.sqrt((d ** 2).mean()), rel=1e-12)


def test_polish_with_the_scaling_after_a_raw_loss_refinement(physics, truth):
    """polish_iterations: the raw-loss result is refined further on the reported metric (scaling
    in the loss). The raw stage is unchanged, the polish's cost never rises, it lowers the
    scaled RMSE the raw stage left, and it is a no-op when the scaling is already in the loss."""
    p = truth.markers + np.array([0.004, -0.003, 0.002])
    mask = np.ones(p.shape[:2], bool)
    base = TR.TrackConfig(iterations=3, window=10, overlap=0, refine_iterations=2,
                          scaling_in_loss=False)
    after = TR.track_markers(p, mask, MARKERS, physics=physics, config=base, x_ik=truth.x)
    polished = TR.track_markers(p, mask, MARKERS, physics=physics, x_ik=truth.x,
                                config=dataclasses.replace(base, polish_iterations=3))
    assert after.polish_history == []
    assert polished.refine_history == after.refine_history
    hist = polished.polish_history
    assert len(hist) in range(2, 5)  # the start, then at most 3 iterations, at least one taken
    assert all(b <= a for a, b in zip(hist, hist[1:]))
    assert polished.marker_rmse_m < after.marker_rmse_m
    again = physics.simulate(polished.rollout.x[:1], polished.rollout.u[None])[0]
    np.testing.assert_allclose(again.x, polished.rollout.x, atol=1e-12)
    joint = TR.track_markers(p, mask, MARKERS, physics=physics, x_ik=truth.x,
                             config=dataclasses.replace(base, scaling_in_loss=True,
                                                        polish_iterations=3))
    assert joint.polish_history == []
    with pytest.raises(ConfigError, match="polish_iterations"):
        TR.TrackConfig(polish_iterations=-1)


def test_presets():
    """"generic" is the defaults; "own-body" fits raw markers, then polishes with the scaling,
    from two starts that differ in the refinement's saturation term."""
    assert preset_starts("generic") == (TR.TrackConfig(),)
    first, second = preset_starts("own-body")
    for own in (first, second):
        assert not own.scaling_in_loss and own.fit_scaling and own.polish_iterations > 0
    assert first.w_saturation == 0 and dataclasses.replace(second, w_saturation=0) == first
    with pytest.raises(ConfigError, match="preset 'tight'"):
        preset_starts("tight")


def test_track_best_keeps_the_start_that_fits_best(physics, truth):
    """track_best runs every start and keeps the least marker RMSE, whatever the order; the
    rollout records which start won and every start's RMSE."""
    T = 10
    trial = Trial(marker_names=MARKERS, p_WM=truth.markers[:T + 1] + 0.003,
                  mask=np.ones((T + 1, len(MARKERS)), bool), rate_hz=1.0 / truth.dt,
                  height_m=truth.height_m, mass_kg=truth.mass_kg, source="truth+3mm")
    weak = TR.TrackConfig(fit_scaling=False, iterations=1, window=T, overlap=0,
                          refine_iterations=0)
    strong = dataclasses.replace(weak, iterations=4, refine_iterations=3)
    singles = [TR.track_trial(trial, physics=physics, config=c) for c in (weak, strong)]
    rmse_cm = [100 * r.marker_rmse_m for r in singles]
    assert rmse_cm[0] != rmse_cm[1]
    for order in ((0, 1), (1, 0)):
        res = track_best(trial, [(weak, strong)[i] for i in order], physics=physics)
        got = [rmse_cm[i] for i in order]
        assert res.rollout.meta["starts_rmse_cm"] == got
        assert res.rollout.meta["start"] == int(np.argmin(got))
        assert 100 * res.marker_rmse_m == min(rmse_cm)
        np.testing.assert_array_equal(res.rollout.u, singles[int(np.argmin(rmse_cm))].rollout.u)
    with pytest.raises(ConfigError, match="no configs"):
        track_best(trial, [], physics=physics)


# ------------------------------------------- studies/multiple_shooting.py (a rejected method)

STUDIES = str(Path(__file__).resolve().parent.parent / "studies")


def _study():
    if STUDIES not in sys.path:
        sys.path.insert(0, STUDIES)
    return importlib.import_module("multiple_shooting")


def test_multiple_shooting_defect_gradient_matches_finite_differences(physics, truth):
    """The defect constraint's AutoDiffXd gradient (from Physics.step_jacobians) against central
    differences of its double evaluation, through a non-identity input gradient."""
    defect = _study().defect_function(physics)
    z = np.concatenate([truth.x[5], truth.u[5], truth.x[6] + 1e-3])
    G = np.random.default_rng(2).normal(size=(z.size, 4))  # z = z0 + G s, seeded on s
    out = defect(InitializeAutoDiff(z, G).ravel())
    value = ExtractValue(out).ravel()
    np.testing.assert_allclose(value, defect(z), atol=1e-14)
    # x_{k+1} enters with weight 1 (q) / dt (v): a known truth for the constant part
    dt = physics.skeleton.dt
    np.testing.assert_allclose(value - defect(np.concatenate([z[:57], truth.x[6]])),
                               np.concatenate([np.full(21, 1e-3), np.full(21, 1e-3 * dt)]),
                               atol=1e-12)
    eps = 1e-6
    fd = np.stack([(defect(z + eps * G[:, j]) - defect(z - eps * G[:, j])) / (2 * eps)
                   for j in range(G.shape[1])], axis=1)
    np.testing.assert_allclose(ExtractGradient(out), fd, atol=1e-6 * np.abs(fd).max())


def test_multiple_shooting_improves_a_short_window(physics, truth):
    """SNOPT on the defect-constrained program, 4 steps from a perturbed start: the tracked
    (re-simulated) markers end closer to the data than the warm start's."""
    steps = 4
    config = TR.TrackConfig(fit_scaling=False, kp=0.0, iterations=3, window=steps, overlap=0)
    markers = truth.markers[:steps + 1]
    mask = np.ones(markers.shape[:2], bool)
    guess = perturbed_guess(truth, 0.01)[:steps + 1]
    u_init = TR.pd_warm_start(physics, guess[0], guess, config.kp)
    X, U, _ = _study().multiple_shooting_window(physics, config, guess[0], u_init, markers, mask,
                                                np.arange(len(MARKERS)))

    def rmse(x):
        return TR.marker_rmse(physics.markers(torch.from_numpy(x[:, :21])).numpy(), markers, mask)

    assert rmse(X) < 0.5 * rmse(physics.simulate(guess[:1], u_init[None])[0].x)
    np.testing.assert_allclose(physics.simulate(X[:1], U[None])[0].x, X, atol=1e-12)

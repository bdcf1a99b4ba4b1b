"""Rerun recordings (.rrd) of measured trials and simulated rollouts, and a reader to check them.

Entity layout (one tree per trial or rollout, so several share one recording):

    world                                   ViewCoordinates FLU (static; Drake: X forward, Y left, Z up), ground/
    world/<name>/skeleton/<body>            Transform3D X_WB per frame (forward kinematics of x)
    world/<name>/skeleton/<body>/<visual>   static X_BG + Boxes3D / Capsules3D / Ellipsoids3D
    world/<name>/markers/{measured,simulated,error}   Points3D with labels (unmeasured markers
                                            left out of their frame); error = LineStrips3D
    world/<name>/contact/{points,spheres,foot_l,foot_r,total,cop}   contact points, GRF arrows, COP
    plots/<name>/joint_angles/<joint>       deg            plots/<name>/joint_torques/<joint>  N m
    plots/<name>/grf/{total,l,r}/{x,y,z}    body weights   plots/<name>/marker_error/<marker>  cm
    plots/<name>/marker_error/RMSE          cm, over the measured markers of each frame
    training/<loss>                         per iteration

Times: timeline "sim_time" in simulated seconds (a trial: seconds from its first frame). State k
and torque k are at k·dt; the contact force of step k acts over (t_k, t_{k+1}] and is logged at
t_{k+1}. GRF arrows are drawn at GRF_ARROW_M_PER_N (1 mm per N: body weight of 75 kg ≈ 0.74 m).
Losses are on the sequence timeline "iteration" (select it in the viewer's time panel).
"""
from __future__ import annotations

import contextlib
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
from pydrake.geometry import Box, Capsule, Cylinder, Ellipsoid, Role, Sphere
from pydrake.multibody.tree import BodyIndex
from scipy.spatial.transform import Rotation

from gaitdrake.body.skeleton import GRAVITY, JOINTS, MARKERS, Subject, load
from gaitdrake.errors import DataError
from gaitdrake.io.records import Rollout, Trial, read_metrics

TIMELINE = "sim_time"
LOSS_TIMELINE = "iteration"
GRF_ARROW_M_PER_N = 1e-3
MEASURED_RGB = (40, 120, 255)
INTERPOLATED_RGB = (170, 90, 255)
SIMULATED_RGB = (255, 100, 30)
ERROR_RGB = (255, 215, 0)
CONTACT_RGB = (0, 190, 90)
TOTAL_GRF_RGB = (230, 40, 200)
# A COP needs a vertical load to be defined; below this (N) the foot is considered unloaded.
MIN_LOAD_N = 1.0


def record_rollouts(path, rollouts: Sequence[Rollout], names: Sequence[str] | None = None, *,
                    losses: dict[str, np.ndarray] | None = None,
                    application_id: str = "gaitdrake") -> Path:
    """Write an .rrd with each rollout as its own entity tree (`world/<name>`, `plots/<name>`).

    rollouts: Rollouts (x [T+1, 42], u [T, 15] N m, contact [T, 8, 3], markers [T+1, M, 3] m,
    optional measured [T+1, M, 3] m); names: one entity-path name each (default rollout_<i>);
    losses: optional {name: [N] per-iteration values or [N, 2] (iteration, value) rows},
    logged under `training/` (see log_losses).
    Returns the path written.
    """
    path = _check_out_path(path)
    rollouts = list(rollouts)
    if not rollouts:
        raise DataError(f"{path}: no rollouts to record")
    names = _names(names, len(rollouts), "rollout", path)
    for rollout, name in zip(rollouts, names):  # fail before a partial file is written
        _skeleton_for(rollout, name)
    for key, values in (losses or {}).items():
        _loss_values(key, values)
    with _open(path, application_id) as rec:
        for rollout, name in zip(rollouts, names):
            log_rollout(rec, rollout, name)
        _log_ground(rec, [r.markers for r in rollouts] + [r.measured for r in rollouts
                                                         if r.measured is not None])
        if losses:
            log_losses(rec, losses)
        kinds = ["joint_angles", "joint_torques", "grf"]
        if any(r.measured is not None for r in rollouts):
            kinds.append("marker_error")
        rec.send_blueprint(make_blueprint(names, kinds, losses_root="training" if losses else None))
    return path


def record_trial(path, trial: Trial, name: str = "trial", *,
                 application_id: str = "gaitdrake") -> Path:
    """Write an .rrd of a measured trial: markers (p_WM [T, M, 3] m), their heights, force plates
    (GRF arrows at the COP; plots in body weights when the mass is known, else N) and gait events.
    """
    path = _check_out_path(path)
    (name,) = _names([name], 1, "trial", path)
    with _open(path, application_id) as rec:
        log_trial(rec, trial, name)
        _log_ground(rec, [trial.p_WM])
        kinds = ["marker_height"]
        if trial.force_plates is not None:
            kinds.append("grf" if trial.mass_kg else "grf_n")
        rec.send_blueprint(make_blueprint([name], kinds, events=bool(trial.events)))
    return path


def record_trials(path, trials: Sequence[Trial], names: Sequence[str], *,
                  application_id: str = "gaitdrake") -> Path:
    """Write an .rrd of several measured trials, each its own entity tree (as record_trial)."""
    path = _check_out_path(path)
    trials = list(trials)
    if not trials:
        raise DataError(f"{path}: no trials to record")
    names = _names(names, len(trials), "trial", path)
    with _open(path, application_id) as rec:
        for trial, name in zip(trials, names):
            log_trial(rec, trial, name)
        _log_ground(rec, [t.p_WM for t in trials])
        kinds = ["marker_height"]
        if any(t.force_plates is not None for t in trials):
            kinds.append("grf" if all(t.mass_kg for t in trials) else "grf_n")
        rec.send_blueprint(make_blueprint(names, kinds, events=any(t.events for t in trials)))
    return path


def log_rollout(rec, rollout: Rollout, root: str) -> None:
    """Log one rollout on `rec` (an rr.RecordingStream) under `world/<root>` and `plots/<root>`.

    The skeleton is rebuilt for the rollout's subject (height_m, mass_kg); body poses come from
    forward kinematics of x[:, :nq] with that plant. `root` may contain '/' for nesting.
    """
    root = _path(root)
    sk = _skeleton_for(rollout, root)
    nq = sk.layout.nq
    t = rollout.times()
    T = rollout.u.shape[0]
    M = rollout.markers.shape[1]
    labels = list(rollout.marker_names) or (list(MARKERS) if M == len(MARKERS)
                                            else [f"m{i}" for i in range(M)])
    world, plots = f"world/{root}", f"plots/{root}"
    rec.log("world", rr.ViewCoordinates.FLU, static=True)

    body_names, p_WB, R_WB = body_poses(sk, rollout.x[:, :nq])
    quat = _quat_xyzw(R_WB)
    drawn = _log_skeleton_geometry(rec, sk, f"{world}/skeleton")
    for b, body in enumerate(body_names):
        if body not in drawn:  # the massless links of the revolute chains have nothing to show
            continue
        rec.send_columns(f"{world}/skeleton/{body}", indexes=[_time(t)],
                         columns=rr.Transform3D.columns(translation=p_WB[:, b],
                                                        quaternion=quat[:, b]))

    _log_points(rec, f"{world}/markers/simulated", t, rollout.markers, labels, SIMULATED_RGB)
    if rollout.measured is not None:
        meas = np.asarray(rollout.measured, float)
        _log_points(rec, f"{world}/markers/measured", t, meas, labels, MEASURED_RGB)
        _log_marker_error(rec, world, plots, t, meas, rollout.markers, labels)

    _log_contact(rec, world, plots, sk, rollout, (np.arange(T) + 1) * rollout.dt)

    q_deg = np.degrees(rollout.x[:, sk.layout.joint_q])
    for j, joint in enumerate(JOINTS):
        _log_series(rec, f"{plots}/joint_angles/{joint}", t, q_deg[:, j])
        _log_series(rec, f"{plots}/joint_torques/{joint}", t[:-1], rollout.u[:, j])


def log_trial(rec, trial: Trial, root: str) -> None:
    """Log a measured trial on `rec` under `world/<root>`, `plots/<root>` and `events/<root>`."""
    root = _path(root)
    world, plots = f"world/{root}", f"plots/{root}"
    t = trial.times()
    rec.log("world", rr.ViewCoordinates.FLU, static=True)
    colors = None
    if trial.interpolated is not None and np.any(trial.interpolated):
        colors = np.where(trial.interpolated[..., None], INTERPOLATED_RGB, MEASURED_RGB)
    _log_points(rec, f"{world}/markers/measured", t, trial.p_WM, list(trial.marker_names),
                MEASURED_RGB, colors=colors)
    for m, marker in enumerate(trial.marker_names):
        _log_series(rec, f"{plots}/marker_height/{_part(marker)}", t, trial.p_WM[:, m, 2])
    fp = trial.force_plates
    if fp is not None:
        tf = np.arange(fp.grf.shape[1]) / fp.rate_hz
        scale, kind = (1.0 / (trial.mass_kg * GRAVITY), "grf") if trial.mass_kg else (1.0, "grf_n")
        for p in range(fp.grf.shape[0]):
            f, cop = fp.grf[p], fp.cop[p]
            ok = np.isfinite(cop).all(1) & np.isfinite(f).all(1) & (f[:, 2] > MIN_LOAD_N)
            _log_arrows(rec, f"{world}/force_plates/plate_{p}", tf, cop, f, ok, CONTACT_RGB)
            for a, axis in enumerate("xyz"):
                _log_series(rec, f"{plots}/{kind}/plate_{p}/{axis}", tf, f[:, a] * scale)
    if trial.events:
        times = np.array([e.time_s for e in trial.events])
        order = np.argsort(times, kind="stable")
        rec.send_columns(f"events/{root}", indexes=[_time(times[order])],
                         columns=rr.TextLog.columns(text=[f"{trial.events[i].side} "
                                                          f"{trial.events[i].kind}"
                                                          for i in order]))


def log_losses(rec, losses: dict[str, np.ndarray], root: str = "training") -> None:
    """Log per-iteration curves → `<root>/<name>` on the sequence timeline "iteration".

    losses: {name: values}, values either [N] (iterations 0..N-1) or [N, 2] rows of
    (iteration, value) for curves sampled sparsely (validation once per epoch). '/' in a name nests.
    """
    root = _path(root)
    for key, values in losses.items():
        it, v = _loss_values(key, values)
        if v.size == 0:
            continue
        rec.send_columns(f"{root}/{_path(key)}",
                         indexes=[rr.TimeColumn(LOSS_TIMELINE, sequence=it)],
                         columns=rr.Scalars.columns(scalars=v))


def make_blueprint(names: Sequence[str], kinds: Sequence[str] = ("joint_angles", "joint_torques",
                                                                "grf", "marker_error"),
                   *, losses_root: str | None = None, events: bool = False):
    """The layout: the 3D world on the left, one time-series view per plot kind on the right,
    each holding that kind for every name (`plots/<name>/<kind>/**`)."""
    titles = {"joint_angles": "joint angles (deg)", "joint_torques": "joint torques (N m)",
              "grf": "GRF (body weights)", "grf_n": "GRF (N)", "marker_error": "marker error (cm)",
              "marker_height": "marker height (m)"}
    paths = [_path(n) for n in names]
    views = [rrb.TimeSeriesView(name=titles.get(k, k), origin="plots",
                                contents=[f"+ plots/{n}/{k}/**" for n in paths]) for k in kinds]
    if losses_root:
        views.append(rrb.TimeSeriesView(name="training losses (timeline: iteration)",
                                        origin=_path(losses_root)))
    if events:
        views.append(rrb.TextLogView(name="gait events", origin="events"))
    world = rrb.Spatial3DView(name="world", origin="world",
                              line_grid=rrb.archetypes.LineGrid3D(visible=True, spacing=0.5))
    return rrb.Blueprint(rrb.Horizontal(world, rrb.Vertical(*views), column_shares=[3, 2]),
                         rrb.TimePanel(timeline=TIMELINE, expanded=True))


def body_poses(skeleton, q: np.ndarray) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    """Forward kinematics of every body but the world.

    q: [T, nq] -> (body names [B], p_WB [T, B, 3] (m), R_WB [T, B, 3, 3]).
    """
    plant = skeleton.plant
    bodies = [plant.get_body(BodyIndex(i)) for i in range(1, plant.num_bodies())]
    ctx = plant.CreateDefaultContext()
    q = np.asarray(q, dtype=float)
    p = np.empty((q.shape[0], len(bodies), 3))
    R = np.empty((q.shape[0], len(bodies), 3, 3))
    for k in range(q.shape[0]):
        plant.SetPositions(ctx, q[k])
        for b, body in enumerate(bodies):
            X = plant.EvalBodyPoseInWorld(ctx, body)
            p[k, b] = X.translation()
            R[k, b] = X.rotation().matrix()
    return tuple(b.name() for b in bodies), p, R


def center_of_pressure(force: np.ndarray, point: np.ndarray) -> np.ndarray:
    """COP of point contacts: force [T, K, 3] (N), point [T, K, 3] (m, NaN = no contact)
    -> [T, 3] vertical-load-weighted mean contact point (m), NaN where the load < MIN_LOAD_N."""
    ok = np.isfinite(point).all(-1)
    w = np.where(ok, np.maximum(force[..., 2], 0.0), 0.0)
    load = w.sum(1)
    cop = np.einsum("tk,tkd->td", w, np.where(ok[..., None], point, 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        cop = cop / load[:, None]
    cop[load < MIN_LOAD_N] = np.nan
    return cop


@dataclass
class RecordedEntity:
    """What one entity holds in a recording read back with rerun's chunk reader.

    static: {component: value of its last static row (a pylist)};
    times: {timeline: [N] (s for durations, int for sequences)}, rows sorted by the first one;
    columns: {component: [N] per-row values (pylists)}.
    """
    static: dict = field(default_factory=dict)
    times: dict = field(default_factory=dict)
    columns: dict = field(default_factory=dict)


def read_recording(path) -> dict[str, RecordedEntity]:
    """Read the first recording store of an .rrd → {entity path without leading '/': entity}."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such recording file")
    try:
        chunks = list(rr.chunk.RrdReader(path).stream())
    except Exception as e:  # rerun raises ValueError/OSError variants for non-rrd files
        raise DataError(f"{path}: not a readable Rerun recording ({e})") from None
    out: dict[str, RecordedEntity] = {}
    for chunk in chunks:
        batch = chunk.to_record_batch()
        ent = out.setdefault(chunk.entity_path.lstrip("/"), RecordedEntity())
        timelines = chunk.timeline_names
        comps = [n for n in batch.schema.names if n not in timelines and not n.startswith("rerun.")]
        if chunk.is_static:
            for c in comps:
                ent.static[c] = batch.column(c).to_pylist()[-1]
            continue
        for tl in timelines:
            col = batch.column(tl)
            vals = (col.cast(pa.int64()).to_numpy() / 1e9 if pa.types.is_duration(col.type)
                    else col.to_numpy())
            ent.times[tl] = np.concatenate([ent.times.get(tl, vals[:0]), vals])
        for c in comps:
            ent.columns.setdefault(c, []).extend(batch.column(c).to_pylist())
    for ent in out.values():
        if ent.times:
            order = np.argsort(next(iter(ent.times.values())), kind="stable")
            ent.times = {k: v[order] for k, v in ent.times.items()}
            ent.columns = {k: [v[i] for i in order] for k, v in ent.columns.items()}
    return out


# ---------------------------------------------------------------------------------------------

def _check_out_path(path) -> Path:
    path = Path(path)
    if path.suffix != ".rrd":
        raise DataError(f"{path}: a recording file must end in .rrd")
    if path.is_dir():
        raise DataError(f"{path}: is a directory, expected a .rrd file path")
    if not path.parent.is_dir():
        raise DataError(f"{path}: output folder {path.parent} does not exist")
    return path


@contextlib.contextmanager
def _open(path: Path, application_id: str):
    """An explicit RecordingStream saving to `path`; flushed and closed on exit, and the partial
    file removed if logging fails."""
    rec = rr.RecordingStream(application_id)
    try:
        rec.save(path)
    except RuntimeError as e:
        raise DataError(f"{path}: cannot write recording ({e})") from None
    try:
        rec.log("world", rr.ViewCoordinates.FLU, static=True)
        yield rec
        rec.flush()
    except BaseException:
        rec.disconnect()
        path.unlink(missing_ok=True)
        raise
    rec.disconnect()


def _skeleton_for(rollout: Rollout, root: str):
    """The (cached) skeleton of the rollout's subject, after checking the rollout's shapes."""
    sk = load(Subject(float(rollout.height_m), float(rollout.mass_kg)))
    _check_rollout(rollout, sk, root)
    return sk


def _loss_values(key, values) -> tuple[np.ndarray, np.ndarray]:
    """-> (iterations [N] int, values [N] float)."""
    v = np.asarray(values, dtype=float)
    if v.ndim == 1:
        return np.arange(v.size), v
    if v.ndim == 2 and v.shape[1] == 2:
        it = v[:, 0]
        if not (np.all(np.isfinite(it)) and np.all(it == np.round(it))):
            raise DataError(f"losses[{key!r}]: the iteration column holds non-integers")
        return it.astype(np.int64), v[:, 1]
    raise DataError(f"losses[{key!r}]: expected [N] values or [N, 2] (iteration, value) rows, "
                    f"got shape {v.shape}")


def _names(names, n: int, default: str, path: Path) -> list[str]:
    names = [f"{default}_{i}" for i in range(n)] if names is None else [str(s) for s in names]
    if len(names) != n:
        raise DataError(f"{path}: {len(names)} names for {n} items")
    if len(set(names)) != n or any(not s.strip("/ ") for s in names):
        raise DataError(f"{path}: names must be distinct and non-empty, got {names}")
    return names


def _part(name: str) -> str:
    return rr.escape_entity_path_part(str(name))


def _path(name: str) -> str:
    """A user name as entity path parts: '/' nests, anything else is escaped."""
    return "/".join(_part(p) for p in str(name).split("/") if p)


def _time(t: np.ndarray):
    return rr.TimeColumn(TIMELINE, duration=np.asarray(t, dtype=float))


def _log_series(rec, entity: str, t: np.ndarray, values: np.ndarray) -> None:
    rec.send_columns(entity, indexes=[_time(t)],
                     columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=float)))


def _log_points(rec, entity, t, p, labels, rgb, colors=None, radius=0.012) -> None:
    """p: [N, M, 3] (m), NaN = not measured; colors: optional [N, M, 3] uint8 per point.

    Non-finite points are left out of their frame (they would poison the viewer's bounds); the
    labels then travel with every frame so that a label always names its own marker.
    """
    ok = np.isfinite(p).all(-1)
    cols = {"positions": p[ok]}
    if colors is not None:
        cols["colors"] = np.asarray(colors, dtype=np.uint8)[ok]
    if ok.all():
        rec.log(entity, rr.Points3D.from_fields(labels=labels, colors=rgb, radii=radius),
                static=True)
    else:
        rec.log(entity, rr.Points3D.from_fields(colors=rgb, radii=radius), static=True)
        cols["labels"] = np.broadcast_to(np.asarray(labels, dtype=str), ok.shape)[ok]
    rec.send_columns(entity, indexes=[_time(t)],
                     columns=rr.Points3D.columns(**cols).partition(ok.sum(1)))


def _log_arrows(rec, entity, t, origins, forces, ok, rgb, labels=None) -> None:
    """origins, forces: [N, K, 3] or [N, 3] (m, N); ok: same leading shape, which to draw."""
    origins, forces, ok = (np.asarray(a) for a in (origins, forces, ok))
    if ok.ndim == 1:
        origins, forces, ok = origins[:, None], forces[:, None], ok[:, None]
    cols = {"origins": origins[ok], "vectors": forces[ok] * GRF_ARROW_M_PER_N}
    if labels is not None:
        cols["labels"] = np.broadcast_to(np.asarray(labels), ok.shape)[ok]
    rec.log(entity, rr.Arrows3D.from_fields(colors=rgb, radii=0.006), static=True)
    rec.send_columns(entity, indexes=[_time(t)],
                     columns=rr.Arrows3D.columns(**cols).partition(ok.sum(1)))


def _log_marker_error(rec, world, plots, t, meas, sim, labels) -> None:
    ok = np.isfinite(meas).all(-1) & np.isfinite(sim).all(-1)
    strips = np.stack([meas[ok], sim[ok]], axis=1)
    rec.log(f"{world}/markers/error", rr.LineStrips3D.from_fields(colors=ERROR_RGB, radii=0.003),
            static=True)
    rec.send_columns(f"{world}/markers/error", indexes=[_time(t)],
                     columns=rr.LineStrips3D.columns(strips=strips).partition(ok.sum(1)))
    err_cm = 100.0 * np.linalg.norm(meas - sim, axis=-1)
    for m, marker in enumerate(labels):
        _log_series(rec, f"{plots}/marker_error/{_part(marker)}", t, err_cm[:, m])
    n = ok.sum(1)
    sq = np.where(ok, err_cm, 0.0) ** 2
    rmse = np.where(n > 0, np.sqrt(sq.sum(1) / np.maximum(n, 1)), np.nan)
    _log_series(rec, f"{plots}/marker_error/RMSE", t, rmse)


def _log_contact(rec, world, plots, sk, rollout: Rollout, tc: np.ndarray) -> None:
    f, p = np.asarray(rollout.contact_force, float), np.asarray(rollout.contact_point, float)
    ok = np.isfinite(p).all(-1)
    sphere_names = np.array([s.name for s in sk.foot_spheres])
    rec.log(f"{world}/contact/points", rr.Points3D.from_fields(colors=CONTACT_RGB, radii=0.008),
            static=True)
    rec.send_columns(f"{world}/contact/points", indexes=[_time(tc)],
                     columns=rr.Points3D.columns(
                         positions=p[ok], labels=np.broadcast_to(sphere_names, ok.shape)[ok]
                     ).partition(ok.sum(1)))
    _log_arrows(rec, f"{world}/contact/spheres", tc, p, f, ok, CONTACT_RGB, labels=sphere_names)
    bw = 1.0 / (rollout.mass_kg * GRAVITY)
    groups = {"total": np.ones(len(sphere_names), bool)}
    for side in ("l", "r"):
        groups[side] = np.array([s.side == side for s in sk.foot_spheres])
    for key, sel in groups.items():
        F = f[:, sel].sum(1)
        cop = center_of_pressure(f[:, sel], p[:, sel])
        entity = f"{world}/contact/{'total' if key == 'total' else 'foot_' + key}"
        _log_arrows(rec, entity, tc, cop, F, np.isfinite(cop).all(1),
                    TOTAL_GRF_RGB if key == "total" else CONTACT_RGB)
        if key == "total":
            has = np.isfinite(cop).all(1)
            rec.log(f"{world}/contact/cop", rr.Points3D.from_fields(colors=TOTAL_GRF_RGB,
                                                                    radii=0.015), static=True)
            rec.send_columns(f"{world}/contact/cop", indexes=[_time(tc)],
                             columns=rr.Points3D.columns(positions=cop[has]).partition(has.astype(int)))
        for a, axis in enumerate("xyz"):
            _log_series(rec, f"{plots}/grf/{key}/{axis}", tc, F[:, a] * bw)


def _log_skeleton_geometry(rec, sk, root: str) -> set[str]:
    """Every body's illustration geometry, static, in its body frame (X_BG), plus the feet's
    contact spheres (wireframe), so the viewer poses them with the body transforms.
    Returns the names of the bodies that got geometry."""
    plant, inspector = sk.plant, sk.scene_graph.model_inspector()
    drawn = set()
    for i in range(1, plant.num_bodies()):
        body = plant.get_body(BodyIndex(i))
        frame = plant.GetBodyFrameIdOrThrow(body.index())
        for gid in inspector.GetGeometries(frame, Role.kIllustration):
            shape = inspector.GetShape(gid)
            X_BG = inspector.GetPoseInFrame(gid)
            entity = f"{root}/{body.name()}/{_part(inspector.GetName(gid).split('::')[-1])}"
            rgba = _diffuse(inspector.GetIllustrationProperties(gid))
            if isinstance(shape, Box):
                arch = rr.Boxes3D(half_sizes=[0.5 * shape.size()], colors=rgba, fill_mode="solid")
            elif isinstance(shape, Capsule):
                # Rerun's capsule runs from the origin along +z; Drake's is centred.
                arch = rr.Capsules3D(lengths=shape.length(), radii=shape.radius(), colors=rgba,
                                     translations=[[0, 0, -0.5 * shape.length()]])
            elif isinstance(shape, Sphere):
                arch = rr.Ellipsoids3D(half_sizes=[[shape.radius()] * 3], colors=rgba,
                                       fill_mode="solid")
            elif isinstance(shape, Ellipsoid):
                arch = rr.Ellipsoids3D(half_sizes=[[shape.a(), shape.b(), shape.c()]],
                                       colors=rgba, fill_mode="solid")
            elif isinstance(shape, Cylinder):
                arch = rr.Cylinders3D(lengths=shape.length(), radii=shape.radius(), colors=rgba)
            else:
                warnings.warn(f"{body.name()}: visual shape {type(shape).__name__} is not drawn")
                continue
            q = X_BG.rotation().ToQuaternion()
            rec.log(entity, rr.Transform3D(translation=X_BG.translation(),
                                           quaternion=rr.Quaternion(xyzw=[q.x(), q.y(), q.z(), q.w()])),
                    static=True)
            rec.log(entity, arch, static=True)
            drawn.add(body.name())
    for side in ("l", "r"):
        spheres = [s for s in sk.foot_spheres if s.side == side]
        body = plant.get_body(spheres[0].body_index).name()
        rec.log(f"{root}/{body}/contact_spheres",
                rr.Ellipsoids3D(centers=[s.p_BS for s in spheres],
                                half_sizes=[[s.radius] * 3 for s in spheres],
                                colors=CONTACT_RGB, labels=[s.name for s in spheres],
                                show_labels=False), static=True)
        drawn.add(body)
    return drawn


def _diffuse(props) -> list[int]:
    if props is not None and props.HasProperty("phong", "diffuse"):
        c = props.GetProperty("phong", "diffuse")
        return [int(round(255 * v)) for v in (c.r(), c.g(), c.b(), c.a())]
    return [200, 200, 200, 255]


def _quat_xyzw(R: np.ndarray) -> np.ndarray:
    """R [..., 3, 3] -> unit quaternions [..., 4] in Rerun's (x, y, z, w) order."""
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat().reshape(R.shape[:-2] + (4,))


def _log_ground(rec, arrays: list[np.ndarray]) -> None:
    """A static ground slab under everything logged: the xy extent of the arrays ([..., 3] m)
    plus a 1 m margin; its top face is 1 mm below the model's ground (z = 0) so that the view's
    grid and the contact points (which sink ~1 mm into the compliant contact) stay visible."""
    xy = np.concatenate([np.asarray(a, float).reshape(-1, 3)[:, :2] for a in arrays])
    xy = xy[np.isfinite(xy).all(1)]
    lo, hi = (xy.min(0) - 1.0, xy.max(0) + 1.0) if len(xy) else (np.full(2, -2.0), np.full(2, 2.0))
    rec.log("world/ground", rr.Boxes3D(centers=[[*(0.5 * (lo + hi)), -0.006]],
                                       half_sizes=[[*(0.5 * (hi - lo)), 0.005]],
                                       colors=[150, 150, 150, 255], fill_mode="solid"),
            static=True)


def _check_rollout(r: Rollout, sk, root: str) -> None:
    nx = sk.layout.nx
    T = r.u.shape[0]
    K = len(sk.foot_spheres)
    problems = []
    if r.x.ndim != 2 or r.x.shape[1] != nx:
        problems.append(f"x has shape {r.x.shape}, expected [T+1, {nx}]")
    if r.u.ndim != 2 or r.u.shape[1] != sk.layout.nu:
        problems.append(f"u has shape {r.u.shape}, expected [T, {sk.layout.nu}]")
    for key in ("contact_force", "contact_point"):
        if getattr(r, key).shape != (T, K, 3):
            problems.append(f"{key} has shape {getattr(r, key).shape}, expected {(T, K, 3)}")
    if r.markers.ndim != 3 or r.markers.shape[2] != 3:
        problems.append(f"markers has shape {r.markers.shape}, expected [T+1, M, 3]")
    elif r.marker_names and len(r.marker_names) != r.markers.shape[1]:
        problems.append(f"{len(r.marker_names)} marker names for {r.markers.shape[1]} markers")
    if r.measured is not None and np.shape(r.measured) != r.markers.shape:
        problems.append(f"measured has shape {np.shape(r.measured)}, markers {r.markers.shape}")
    if not np.all(np.isfinite(r.x)):
        problems.append("x has non-finite values")
    if not r.dt > 0:
        problems.append(f"dt = {r.dt} s is not positive")
    if problems:
        raise DataError(f"rollout {root!r}: " + "; ".join(problems))


# metrics.jsonl fields that index a row rather than measure anything
BOOKKEEPING = frozenset({"kind", "iteration", "epoch", "stage", "length", "seconds"})


def run_losses(run_dir) -> dict[str, np.ndarray]:
    """Training curves of RUN_DIR/metrics.jsonl: {"<kind>/<field>": [N, 2] (iteration, value)}
    for every numeric field of its rows (kind = "train" per iteration, "val" per epoch)."""
    path = Path(run_dir) / "metrics.jsonl"
    rows, bad = read_metrics(path)
    curves: dict[str, list] = {}
    for row in rows:
        kind = str(row.get("kind", "train"))
        for key, value in row.items():
            if key in BOOKKEEPING or isinstance(value, bool) or not isinstance(value, (int, float)):
                continue
            curves.setdefault(f"{kind}/{key}", []).append((row["iteration"], value))
    if bad:
        print(f"gaitdrake: {path}: skipped {bad} unreadable line(s)", file=sys.stderr)
    return {k: np.array(v, dtype=float) for k, v in curves.items()}

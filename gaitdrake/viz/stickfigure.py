"""A static picture of a rollout for reports: sagittal (x-z) stick figures in a row of panels.

Each panel is one instant, evenly spaced over the rollout: the kinematic tree drawn between body
origins, the long axis of each visual segment (trunk, arms, thighs, shanks, feet), the head, the
foot contact spheres' outline heel → toe, the simulated markers (and the measured ones, when the
rollout has them) and the ground line z = 0. Left side blue, right side red, midline black.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Circle
from pydrake.geometry import Box, Capsule, Cylinder, Role, Sphere
from pydrake.multibody.tree import JointIndex

from gaitdrake.body.skeleton import Subject, load
from gaitdrake.errors import DataError
from gaitdrake.io.records import Rollout
from gaitdrake.viz.recording import body_poses

PANEL_W_IN, PANEL_H_IN, DPI = 2.0, 4.0, 100  # each panel 200 x 400 px
_SIDE_COLOR = {"l": "tab:blue", "r": "tab:red", "": "black"}


def stick_figure_png(path, rollout: Rollout, n_frames: int = 8) -> Path:
    """Write a PNG of `n_frames` sagittal stick figures at evenly spaced times of `rollout`.

    The image is n_frames · 200 px wide and 400 px high. Returns the path written.
    """
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise DataError(f"{path}: a stick-figure file must end in .png")
    if not path.parent.is_dir():
        raise DataError(f"{path}: output folder {path.parent} does not exist")
    n_states = rollout.x.shape[0]
    if not 1 <= int(n_frames) <= n_states:
        raise DataError(f"{path}: n_frames = {n_frames}, expected 1..{n_states} (the rollout's states)")
    sk = load(Subject(float(rollout.height_m), float(rollout.mass_kg)))
    if rollout.x.ndim != 2 or rollout.x.shape[1] != sk.layout.nx:
        raise DataError(f"{path}: rollout x has shape {rollout.x.shape}, expected [T+1, {sk.layout.nx}]")
    frames = np.unique(np.round(np.linspace(0, n_states - 1, int(n_frames))).astype(int))
    names, p_WB, R_WB = body_poses(sk, rollout.x[frames, :sk.layout.nq])
    segments = _segments(sk, names)
    height = sk.subject.height_m

    n = len(frames)
    fig = Figure(figsize=(PANEL_W_IN * int(n_frames), PANEL_H_IN), dpi=DPI)
    axes = fig.subplots(1, int(n_frames), sharey=True, squeeze=False)[0]
    for ax in axes[n:]:  # fewer distinct states than panels asked for: leave the rest blank
        ax.set_axis_off()
    for i, (ax, k) in enumerate(zip(axes, frames)):
        for side, pts_fn in segments:
            pts = pts_fn(p_WB[i], R_WB[i])
            ax.plot(pts[:, 0], pts[:, 2], "-", color=_SIDE_COLOR[side], lw=1.6,
                    solid_capstyle="round")
        head = _head(sk, names, p_WB[i], R_WB[i])
        if head is not None:
            ax.add_patch(Circle((head[0][0], head[0][2]), head[1], fill=False, color="black", lw=1.4))
        sim = rollout.markers[k]
        ax.plot(sim[:, 0], sim[:, 2], "o", ms=2.5, color="tab:orange", label="simulated")
        if rollout.measured is not None:
            meas = rollout.measured[k]
            ax.plot(meas[:, 0], meas[:, 2], "x", ms=3, color="tab:green", label="measured")
        cx = p_WB[i, names.index("pelvis"), 0]
        ax.axhline(0.0, color="0.4", lw=1.0)
        ax.set_xlim(cx - 0.3 * height, cx + 0.3 * height)
        ax.set_ylim(-0.05 * height, 1.1 * height)
        ax.set_aspect("equal", adjustable="box")
        ax.set_title(f"t = {k * rollout.dt:.2f} s", fontsize=9)
        ax.tick_params(labelsize=7)
        ax.set_xlabel("x (m)", fontsize=8)
    axes[0].set_ylabel("z (m)", fontsize=8)
    if rollout.measured is not None:
        axes[0].legend(fontsize=6, loc="upper left")
    fig.subplots_adjust(left=0.35 / int(n_frames) + 0.02, right=0.99, bottom=0.12, top=0.93,
                        wspace=0.15)
    fig.savefig(path, dpi=DPI)
    return path


def _side(name: str) -> str:
    return name[-1] if name.endswith(("_l", "_r")) else ""


def _segments(sk, names):
    """[(side, fn(p_WB [B, 3], R_WB [B, 3, 3]) -> points [K, 3])] for one skeleton."""
    plant, inspector = sk.plant, sk.scene_graph.model_inspector()
    out = []
    for j in range(plant.num_joints()):
        joint = plant.get_joint(JointIndex(j))
        parent, child = joint.parent_body().name(), joint.child_body().name()
        if parent in names and child in names:
            a, b = names.index(parent), names.index(child)
            out.append((_side(child), lambda p, R, a=a, b=b: p[[a, b]]))
    feet = {plant.get_body(s.body_index).name() for s in sk.foot_spheres}
    for b, name in enumerate(names):
        frame = plant.GetBodyFrameIdOrThrow(plant.GetBodyByName(name).index())
        for gid in inspector.GetGeometries(frame, Role.kIllustration):
            shape, X = inspector.GetShape(gid), inspector.GetPoseInFrame(gid)
            if name in feet:  # the sole outline below says more than the foot box's axis
                continue
            if isinstance(shape, (Capsule, Cylinder)):
                half = 0.5 * shape.length()
                axis = X.rotation().matrix()[:, 2]
            elif isinstance(shape, Box):
                size = shape.size()
                i = int(np.argmax(size))
                half = 0.5 * size[i]
                axis = X.rotation().matrix()[:, i]
            else:
                continue
            ends = np.array([X.translation() - half * axis, X.translation() + half * axis])
            side = _side(inspector.GetName(gid).split("::")[-1]) or _side(name)
            out.append((side, lambda p, R, b=b, ends=ends: p[b] + ends @ R[b].T))
    for side in ("l", "r"):
        spheres = [s for s in sk.foot_spheres if s.side == side]
        order = sorted(spheres, key=lambda s: s.p_BS[0])  # heel to toe along the foot's x
        b = names.index(plant.get_body(order[0].body_index).name())
        pts = np.array([s.p_BS - [0.0, 0.0, s.radius] for s in order])  # sole, not centres
        out.append((side, lambda p, R, b=b, pts=pts: p[b] + pts @ R[b].T))
    return out


def _head(sk, names, p, R):
    """(centre [3] (m), radius (m)) of the first illustration sphere, or None."""
    plant, inspector = sk.plant, sk.scene_graph.model_inspector()
    for b, name in enumerate(names):
        frame = plant.GetBodyFrameIdOrThrow(plant.GetBodyByName(name).index())
        for gid in inspector.GetGeometries(frame, Role.kIllustration):
            shape = inspector.GetShape(gid)
            if isinstance(shape, Sphere):
                return p[b] + R[b] @ inspector.GetPoseInFrame(gid).translation(), shape.radius()
    return None

"""Exports for the OpenSim ecosystem: markers (.trc), joint angles (.mot), external loads (.mot + .xml).

Axes: OpenSim's ground frame is Y up, X forward, Z right; ours is Z up, X forward, Y left. Every
position, force and torque is rotated at this file boundary by R_OW (x, y, z) -> (x, z, −y), a
proper rotation, so the exported files load into OpenSim upright and right-handed.

Joint-angle files keep gaitdrake's coordinate names (`coordinate_names`: pelvis_rx/ry/rz and
pelvis_x/y/z in gaitdrake's Z-up world, then the 15 `JOINTS`) with angles in degrees
(`inDegrees=yes`), translations in metres.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from gaitdrake.body.skeleton import BASE_Q, JOINTS
from gaitdrake.errors import DataError
from gaitdrake.io.records import Trial
from gaitdrake.io.trc import write_trc as write_model_trc

R_OW = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # ours -> OpenSim


def to_opensim(v: np.ndarray) -> np.ndarray:
    """[..., 3] vectors in gaitdrake's world -> OpenSim's ground axes (same units)."""
    return np.asarray(v, dtype=float) @ R_OW.T


def write_trc(path, marker_names: Sequence[str], p_WM: np.ndarray, rate_hz: float) -> Path:
    """Markers p_WM [T, M, 3] (m, gaitdrake world; NaN = missing) -> OpenSim TRC in mm.

    Missing samples are written as empty fields, which OpenSim reads as gaps.
    """
    path = Path(path)
    p = np.asarray(p_WM, dtype=float)
    if p.ndim != 3 or p.shape[2] != 3 or p.shape[1] != len(marker_names):
        raise DataError(f"{path}: markers must be [T, {len(marker_names)}, 3], got {p.shape}")
    if not rate_hz > 0:
        raise DataError(f"{path}: rate {rate_hz} Hz is not positive")
    p_O = to_opensim(p)  # OpenSim's Y-up axes; the TRC layout itself is gaitdrake.io.trc's
    trial = Trial(marker_names=tuple(marker_names), p_WM=p_O, mask=np.isfinite(p_O).all(axis=2),
                  rate_hz=float(rate_hz), source=str(path))
    return write_model_trc(path, trial, units="mm")


def _write_mot(path: Path, columns: Sequence[str], data: np.ndarray, in_degrees: bool) -> Path:
    """OpenSim Storage (.mot): header, then a tab-separated table whose first column is time."""
    head = [path.name, "version=1", f"nRows={data.shape[0]}", f"nColumns={data.shape[1]}",
            f"inDegrees={'yes' if in_degrees else 'no'}", "endheader", "\t".join(columns)]
    body = ["\t".join(f"{x:.8g}" for x in row) for row in data]
    path.write_text("\n".join(head + body) + "\n")
    return path


def write_ik_mot(path, t: np.ndarray, q: np.ndarray, skeleton) -> Path:
    """Joint trajectories q [T, 21] at times t [T] (s) -> OpenSim motion, rotations in degrees."""
    path = Path(path)
    q = np.asarray(q, dtype=float)
    L = skeleton.layout
    if q.ndim != 2 or q.shape[1] != L.nq or len(t) != q.shape[0]:
        raise DataError(f"{path}: q must be [T, {L.nq}] with T times, got {q.shape} and {len(t)}")
    out = q.copy()
    rot = np.ones(L.nq, dtype=bool)
    rot[L.base_xyz_q] = False
    out[:, rot] = np.degrees(out[:, rot])
    return _write_mot(path, ("time",) + coordinate_names(L), np.column_stack([t, out]), True)


def coordinate_names(layout) -> tuple[str, ...]:
    """[21] names of q in q order: `BASE_Q` (pelvis_rx ... pelvis_z) and `JOINTS` names."""
    names = [""] * layout.nq
    for n in BASE_Q + JOINTS:
        names[layout.q_index(n)] = n
    return tuple(names)


GRF_COLUMNS = ("ground_force_vx", "ground_force_vy", "ground_force_vz",
               "ground_force_px", "ground_force_py", "ground_force_pz")
TORQUE_COLUMNS = ("ground_torque_x", "ground_torque_y", "ground_torque_z")


def write_external_loads(path, t: np.ndarray, loads: dict[str, dict[str, np.ndarray]]) -> Path:
    """Per-foot GRF, COP and free moment -> OpenSim external-loads .mot (OpenSim axes).

    t [T] (s); loads = {"r": {"grf": [T, 3] N, "cop": [T, 3] m (NaN = unloaded),
    "free_moment": [T] N m about the vertical}, "l": {...}}. The right foot gets the plain
    column names, the left the "1_" prefix (the OpenSim example convention). Also writes
    `<stem>_external_loads.xml` applying them to calcn_r / calcn_l.
    """
    path = Path(path)
    cols, blocks, torques = ["time"], [], []
    for prefix, side in (("", "r"), ("1_", "l")):
        if side not in loads:
            raise DataError(f"{path}: no loads for foot {side!r}")
        d = loads[side]
        grf, cop, tz = (np.asarray(d[k], dtype=float) for k in ("grf", "cop", "free_moment"))
        if grf.shape != (len(t), 3) or cop.shape != (len(t), 3) or tz.shape != (len(t),):
            raise DataError(f"{path}: foot {side!r} loads must be [T, 3], [T, 3], [T] for T={len(t)}")
        # OpenSim cannot read NaN: an unloaded foot's COP sits at the origin with zero force
        blocks.append(np.column_stack([to_opensim(grf), to_opensim(np.nan_to_num(cop))]))
        torques.append(to_opensim(np.column_stack([np.zeros_like(tz), np.zeros_like(tz), tz])))
        cols += [prefix + c for c in GRF_COLUMNS]
    for prefix, _ in (("", "r"), ("1_", "l")):
        cols += [prefix + c for c in TORQUE_COLUMNS]
    data = np.column_stack([np.asarray(t, dtype=float)] + blocks + torques)
    _write_mot(path, cols, data, True)
    xml = path.with_name(path.stem + "_external_loads.xml")
    forces = []
    for prefix, side in (("", "r"), ("1_", "l")):
        forces.append(f"""      <ExternalForce name="{side}_foot_grf">
        <applied_to_body>calcn_{side}</applied_to_body>
        <force_expressed_in_body>ground</force_expressed_in_body>
        <point_expressed_in_body>ground</point_expressed_in_body>
        <force_identifier>{prefix}ground_force_v</force_identifier>
        <point_identifier>{prefix}ground_force_p</point_identifier>
        <torque_identifier>{prefix}ground_torque_</torque_identifier>
        <data_source_name>Unassigned</data_source_name>
      </ExternalForce>""")
    xml.write_text(f"""<?xml version="1.0" encoding="UTF-8" ?>
<OpenSimDocument Version="40000">
  <ExternalLoads name="externalloads">
    <objects>
{chr(10).join(forces)}
    </objects>
    <datafile>{path.name}</datafile>
  </ExternalLoads>
</OpenSimDocument>
""")
    return path


def read_mot(path) -> tuple[dict[str, str], list[str], np.ndarray]:
    """Read an OpenSim .mot/.sto back: (header key=value pairs, column names, data [T, C])."""
    path = Path(path)
    lines = path.read_text().splitlines()
    try:
        end = lines.index("endheader")
    except ValueError:
        raise DataError(f"{path}: no 'endheader' line, not an OpenSim storage file") from None
    header = dict(line.split("=", 1) for line in lines[:end] if "=" in line)
    cols = lines[end + 1].split("\t")
    rows = [[float(x) for x in line.split("\t")] for line in lines[end + 2:] if line.strip()]
    return header, cols, np.array(rows).reshape(len(rows), len(cols))

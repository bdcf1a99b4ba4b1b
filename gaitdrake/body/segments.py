"""Per-segment scale factors and per-marker offsets applied to the (height-scaled) skeleton SDF.

A calibrated subject differs from the height-scaled model by
  - a scale factor per segment, relative to the height-scaled model (`SCALE_NAMES`): the pelvis
    by width (y) and height (x and z; the hip joint centres, placed Bell-style as fractions of
    the inter-ASIS width, move with the pelvis), the trunk, and each thigh, shank and foot
    uniformly. A segment's scale stretches everything expressed in its body frame: the origins
    of its child bodies (joint centres), its inertial, visual and contact geometry and its
    markers' nominal placements.
  - an offset per marker (m, in its body's frame) added to the scaled nominal placement.
Segment masses follow the volume (sx·sy·sz) and are renormalised to the subject's mass; the
principal inertias follow the mass and the squares of the two perpendicular scales.
"""
from __future__ import annotations

import numpy as np

SCALE_NAMES = ("pelvis_width", "pelvis_height", "trunk", "thigh_l", "thigh_r", "shank_l",
               "shank_r", "foot_l", "foot_r")
SCALE_BOUNDS = (0.7, 1.3)  # anthropometric range relative to the height-scaled model
MAX_OFFSET_M = 0.1  # a marker further than this from its nominal placement is not that marker

BODY_SEGMENT = {
    "pelvis": "pelvis", "lumbar_l1": "trunk", "lumbar_l2": "trunk", "torso": "trunk",
    "hip_l_l1": "thigh_l", "hip_l_l2": "thigh_l", "femur_l": "thigh_l", "tibia_l": "shank_l",
    "talus_l": "foot_l", "calcn_l": "foot_l",
    "hip_r_l1": "thigh_r", "hip_r_l2": "thigh_r", "femur_r": "thigh_r", "tibia_r": "shank_r",
    "talus_r": "foot_r", "calcn_r": "foot_r",
}


def axis_scales(body: str, scales: dict[str, float]) -> np.ndarray:
    """[3] scale of body-frame x, y, z of `body` under `scales` (missing names count as 1)."""
    seg = BODY_SEGMENT[body]
    if seg == "pelvis":
        h, w = scales.get("pelvis_height", 1.0), scales.get("pelvis_width", 1.0)
        return np.array([h, w, h])
    return np.full(3, scales.get(seg, 1.0))


def check(scales: dict[str, float], offsets: dict[str, tuple], marker_names) -> None:
    """Raise ValueError naming the first unknown or out-of-range scale or offset."""
    lo, hi = SCALE_BOUNDS
    for name, s in scales.items():
        if name not in SCALE_NAMES:
            raise ValueError(f"unknown segment scale {name!r}; known: {' '.join(SCALE_NAMES)}")
        if not (lo <= s <= hi):
            raise ValueError(f"segment scale {name} = {s} is outside {lo}-{hi}")
    for name, d in offsets.items():
        if name not in marker_names:
            raise ValueError(f"offset of unknown marker {name!r}")
        if len(d) != 3 or not np.all(np.abs(d) <= MAX_OFFSET_M):
            raise ValueError(f"offset of marker {name} = {tuple(d)} is not 3 values within "
                             f"±{MAX_OFFSET_M} m")


def _floats(el) -> list[float]:
    return [float(v) for v in el.text.split()]


def _set(el, vals) -> None:
    el.text = " ".join(repr(float(v)) for v in vals)


def _scale_pose(pose_el, s: np.ndarray, add=(0.0, 0.0, 0.0)) -> None:
    """Scale the translation of an SDF <pose> by s [3] (and add `add`), keeping its rpy."""
    v = _floats(pose_el)
    _set(pose_el, list(np.asarray(v[:3]) * s + np.asarray(add)) + v[3:])


def _link_origins(root) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """({link: model-frame origin [3]}, {child link: parent link}) of the SDF."""
    links = {l.get("name"): l for l in root.iter("link")}
    old = {n: np.asarray(_floats(l.find("pose"))[:3]) for n, l in links.items()}
    parent = {j.find("child").text: j.find("parent").text for j in root.iter("joint")}
    return old, parent


def _apply_links(root, scales: dict[str, float]) -> None:
    """Move each link's origin (each child's offset from its parent, all link frames parallel at
    q = 0, stretched by the parent's scales) and scale its body-frame contents."""
    old, parent = _link_origins(root)
    new: dict[str, np.ndarray] = {}

    def origin(name):
        if name not in new:
            p = parent.get(name)
            new[name] = old[name] if p is None else (
                origin(p) + axis_scales(p, scales) * (old[name] - old[p]))
        return new[name]

    for link in root.iter("link"):
        name = link.get("name")
        pose = link.find("pose")
        v = _floats(pose)
        _set(pose, list(origin(name)) + v[3:])
        s = axis_scales(name, scales)
        for child in link:
            if child.tag in ("inertial", "visual", "collision") and child.find("pose") is not None:
                _scale_pose(child.find("pose"), s)
        for geom in link.iter("geometry"):
            _scale_geometry(geom, s)


def _scale_geometry(geom, s: np.ndarray) -> None:
    for el in geom.iter("size"):
        _set(el, np.asarray(_floats(el)) * s)
    iso = float(np.cbrt(np.prod(s)))
    for tag in ("radius", "length"):
        for el in geom.iter(tag):
            _set(el, np.asarray(_floats(el)) * iso)


def _apply_inertia(root, scales: dict[str, float]) -> None:
    """Masses ∝ volume, renormalised to the current total; principal inertias ∝ mass and the
    mean square of the two perpendicular scales."""
    inertials = [(l.get("name"), l.find("inertial")) for l in root.iter("link")]
    total = sum(_floats(i.find("mass"))[0] for _, i in inertials)
    raw = {n: _floats(i.find("mass"))[0] * float(np.prod(axis_scales(n, scales)))
           for n, i in inertials}
    k = total / sum(raw.values())
    for name, inertial in inertials:
        m_old = _floats(inertial.find("mass"))[0]
        if m_old == 0.0:
            continue
        m_new = raw[name] * k
        _set(inertial.find("mass"), [m_new])
        s = axis_scales(name, scales)
        perp = {"ixx": (1, 2), "iyy": (0, 2), "izz": (0, 1)}
        for el in inertial.find("inertia"):
            if el.tag in perp:
                a, b = perp[el.tag]
                _set(el, [_floats(el)[0] * (m_new / m_old) * 0.5 * (s[a] ** 2 + s[b] ** 2)])


def _apply_markers(root, scales: dict[str, float], offsets: dict[str, tuple]) -> None:
    for frame in root.iter("frame"):
        body = frame.get("attached_to")
        _scale_pose(frame.find("pose"), axis_scales(body, scales),
                    offsets.get(frame.get("name"), (0.0, 0.0, 0.0)))


def apply(root, scales: dict[str, float], offsets: dict[str, tuple]) -> None:
    """Edit the parsed SDF `root` (already scaled to the subject's height and mass) in place."""
    _apply_links(root, scales)
    _apply_inertia(root, scales)
    _apply_markers(root, scales, offsets)

"""Generate models/skeleton.sdf from the anthropometric table (run: python models/build_skeleton.py).

The SDF is the model of record; this script documents how every number in it was derived and
`tests/test_skeleton.py` checks that it reproduces the committed file exactly.

Reference subject: adult male, 1.75 m, 75 kg.

Sources
- Segment masses, centre-of-mass locations, radii of gyration and lengths:
  de Leva P. (1996) Adjustments to Zatsiorsky-Seluyanov's segment inertia parameters.
  J Biomech 29(9):1223-1230, Table 4 (males; reference stature 1.741 m).
- Standing heights of the ankle (lateral malleolus, 0.039 H) and hip (0.530 H):
  Winter D.A. (2009) Biomechanics and Motor Control of Human Movement, 4th ed., Fig. 4.1.
- Hip joint centre relative to the ASIS: Bell A.L., Pedersen D.R., Brand R.A. (1990)
  J Biomech 23(6):617-621 (14 % posterior, 30 % inferior, 36 % lateral of the inter-ASIS
  distance); inter-ASIS distance 0.146 H.
- Joint ranges of motion: AAOS (1965/1994) normal ranges and the OpenSim gait2392 model
  (Delp et al. 1990, IEEE TBME 37:757); subtalar axis from Inman (1976), 42 deg above the
  horizontal and 23 deg medial to the foot's long axis.
- Marker placement: Vicon Plug-in-Gait product guide (lower body and trunk).

Frames: Z up, X forward, Y left (Drake world convention). Every joint is revolute; 3-DoF joints
are chains of revolutes through massless links (see README "Joint model").
"""
from __future__ import annotations

import math
from pathlib import Path

HEIGHT = 1.75  # m
MASS = 75.0  # kg
DE_LEVA_STATURE = 1.741  # m, reference stature of de Leva's male table
S = HEIGHT / DE_LEVA_STATURE

# de Leva 1996, males: mass fraction, length (mm), CoM (% length from proximal end),
# radii of gyration (% length) about sagittal (x... anteroposterior axis), transverse, longitudinal.
DE_LEVA = {
    "head": dict(m=0.0694, L=242.9, com=50.02, r=(30.3, 31.5, 26.1)),
    "upper_trunk": dict(m=0.1596, L=242.1, com=50.66, r=(50.5, 32.0, 46.5)),
    "middle_trunk": dict(m=0.1633, L=215.5, com=45.02, r=(48.2, 38.3, 46.8)),
    "lower_trunk": dict(m=0.1117, L=145.7, com=61.15, r=(61.5, 55.1, 58.7)),
    "upper_arm": dict(m=0.0271, L=281.7, com=57.72, r=(28.5, 26.9, 15.8)),
    "forearm": dict(m=0.0162, L=268.9, com=45.74, r=(27.6, 26.5, 12.1)),
    "hand": dict(m=0.0061, L=86.2, com=79.00, r=(62.8, 51.3, 40.1)),
    "thigh": dict(m=0.1416, L=422.2, com=40.95, r=(32.9, 32.9, 14.9)),
    "shank": dict(m=0.0433, L=434.0, com=44.59, r=(25.5, 24.9, 10.3)),
    "foot": dict(m=0.0137, L=258.1, com=44.15, r=(25.7, 24.5, 12.4)),
}

ANKLE_H = 0.039 * HEIGHT  # lateral malleolus above the floor, standing
HIP_H = 0.530 * HEIGHT  # hip joint centre above the floor, standing
L_THIGH = DE_LEVA["thigh"]["L"] * 1e-3 * S
# The shank is what is left between the hip-to-knee length and the malleolus height.
L_SHANK = HIP_H - ANKLE_H - L_THIGH
IAD = 0.146 * HEIGHT  # inter-ASIS distance
HJC = (-0.14 * IAD, 0.36 * IAD, -0.30 * IAD)  # from the ASIS midpoint (x, |y|, z)
# Trunk and head lengths scaled so that the vertex lands at the stature.
_TRUNK_HEAD_MM = sum(DE_LEVA[k]["L"] for k in ("lower_trunk", "middle_trunk", "upper_trunk", "head"))
K_TRUNK = (HEIGHT - HIP_H) / (_TRUNK_HEAD_MM * 1e-3)
L_LOWER = DE_LEVA["lower_trunk"]["L"] * 1e-3 * K_TRUNK  # hip-centre line to omphalion
L_MIDDLE = DE_LEVA["middle_trunk"]["L"] * 1e-3 * K_TRUNK  # omphalion to xiphion
L_UPPER = DE_LEVA["upper_trunk"]["L"] * 1e-3 * K_TRUNK  # xiphion to cervicale
L_HEAD = DE_LEVA["head"]["L"] * 1e-3 * K_TRUNK  # cervicale to vertex
LUMBAR_X = -0.03 * S  # the lumbar joint (about L4/L5) lies posterior to the hip-centre line

CONTACT = dict(stiffness=1.0e6, relaxation_time=0.005, mu=0.8)  # N/m, s, -
FOOT_SPHERES = {  # name: (x from ankle, y toward medial (+) , radius); all on the sole plane
    "heel": (-0.040, 0.000, 0.025),
    "met1": (0.135, 0.030, 0.020),
    "met5": (0.110, -0.035, 0.020),
    "toe": (0.180, 0.005, 0.018),
}


def _seg_inertia(name: str, length: float, mass: float) -> tuple[float, float, float]:
    """Principal moments (kg m^2) about (x, y, z) at the CoM from de Leva's radii of gyration.

    de Leva's order is (sagittal, transverse, longitudinal): sagittal = about the medio-lateral
    axis (our y), transverse = about the antero-posterior axis (our x), longitudinal = z.
    """
    r_sag, r_tr, r_lon = (p * 1e-2 * length for p in DE_LEVA[name]["r"])
    return (mass * r_tr**2, mass * r_sag**2, mass * r_lon**2)


def _hat() -> tuple[float, tuple[float, float, float], tuple[float, float, float]]:
    """Head-arms-trunk above the lumbar joint: mass, CoM and principal inertia (composite).

    Parts are stacked on the trunk's long axis (arms hanging beside it) and combined with the
    parallel-axis theorem; origin at the lumbar joint, which lies -LUMBAR_X behind the midline.
    """
    parts = []  # (mass, (x, y, z) com, (Ixx, Iyy, Izz))
    z0 = 0.0
    for name, L in (("middle_trunk", L_MIDDLE), ("upper_trunk", L_UPPER)):
        m = DE_LEVA[name]["m"] * MASS
        # the middle/upper trunk's proximal end is the upper end in de Leva's table
        zc = z0 + L * (1 - DE_LEVA[name]["com"] * 1e-2)
        parts.append((m, (-LUMBAR_X, 0.0, zc), _seg_inertia(name, L, m)))
        z0 += L
    m = DE_LEVA["head"]["m"] * MASS
    parts.append((m, (-LUMBAR_X, 0.0, z0 + L_HEAD * (1 - DE_LEVA["head"]["com"] * 1e-2)),
                  _seg_inertia("head", L_HEAD, m)))
    shoulder_z = z0 - 0.03 * S
    for side in (1, -1):
        z = shoulder_z
        for name in ("upper_arm", "forearm", "hand"):
            L = DE_LEVA[name]["L"] * 1e-3 * S
            m = DE_LEVA[name]["m"] * MASS
            parts.append((m, (-LUMBAR_X, side * 0.19 * S, z - L * DE_LEVA[name]["com"] * 1e-2),
                          _seg_inertia(name, L, m)))
            z -= L
    M = sum(p[0] for p in parts)
    c = tuple(sum(p[0] * p[1][k] for p in parts) / M for k in range(3))
    inertia = [0.0, 0.0, 0.0]
    for m, p, I in parts:
        d = [p[k] - c[k] for k in range(3)]
        inertia[0] += I[0] + m * (d[1] ** 2 + d[2] ** 2)
        inertia[1] += I[1] + m * (d[0] ** 2 + d[2] ** 2)
        inertia[2] += I[2] + m * (d[0] ** 2 + d[1] ** 2)
    return M, c, tuple(inertia)


def _f(v: float) -> str:
    return f"{v:.6g}"


def _pose(xyz, rpy=(0.0, 0.0, 0.0)) -> str:
    return " ".join(_f(v) for v in (*xyz, *rpy))


def _inertial(mass, com, inertia) -> str:
    ixx, iyy, izz = inertia
    return (f"""      <inertial>
        <pose>{_pose(com)}</pose>
        <mass>{_f(mass)}</mass>
        <inertia><ixx>{_f(ixx)}</ixx><iyy>{_f(iyy)}</iyy><izz>{_f(izz)}</izz>"""
            """<ixy>0</ixy><ixz>0</ixz><iyz>0</iyz></inertia>
      </inertial>
""")


def _link(name, pose_xyz, inertial: str, visuals: str = "", collisions: str = "") -> str:
    return (f"""    <link name="{name}">
      <pose relative_to="__model__">{_pose(pose_xyz)}</pose>
{inertial}{visuals}{collisions}    </link>
""")


def _massless(name, pose_xyz) -> str:
    return _link(name, pose_xyz, _inertial(0.0, (0, 0, 0), (0, 0, 0)))


def _visual(name, pose_xyz, geometry: str, rpy=(0.0, 0.0, 0.0), rgba="0.85 0.8 0.72 1") -> str:
    return (f"""      <visual name="{name}">
        <pose>{_pose(pose_xyz, rpy)}</pose>
        <geometry>{geometry}</geometry>
        <material><diffuse>{rgba}</diffuse></material>
      </visual>
""")


def _capsule(radius, length) -> str:
    return f"<capsule><radius>{_f(radius)}</radius><length>{_f(length)}</length></capsule>"


def _collision_sphere(name, xyz, radius) -> str:
    c = CONTACT
    return (f"""      <collision name="{name}">
        <pose>{_pose(xyz)}</pose>
        <geometry><sphere><radius>{_f(radius)}</radius></sphere></geometry>
        <drake:proximity_properties>
          <drake:point_contact_stiffness>{_f(c['stiffness'])}</drake:point_contact_stiffness>
          <drake:relaxation_time>{_f(c['relaxation_time'])}</drake:relaxation_time>
          <drake:mu_dynamic>{_f(c['mu'])}</drake:mu_dynamic>
          <drake:mu_static>{_f(c['mu'])}</drake:mu_static>
        </drake:proximity_properties>
      </collision>
""")


def _joint(name, parent, child, axis, lo_deg, hi_deg, damping) -> str:
    ax = " ".join(_f(a) for a in axis)
    return (f"""    <joint name="{name}" type="revolute">
      <parent>{parent}</parent>
      <child>{child}</child>
      <axis>
        <xyz expressed_in="__model__">{ax}</xyz>
        <limit><lower>{_f(math.radians(lo_deg))}</lower><upper>{_f(math.radians(hi_deg))}</upper>"""
            f"""<effort>0</effort></limit>
        <dynamics><damping>{_f(damping)}</damping></dynamics>
      </axis>
    </joint>
""")


def _frame(name, body, xyz) -> str:
    return f'    <frame name="{name}" attached_to="{body}"><pose relative_to="{body}">{_pose(xyz)}</pose></frame>\n'


# Joint ranges (deg), positive direction named by the joint; passive damping (N m s/rad) is the
# implicit (SAP) viscous term that keeps explicit torque control stable at dt = 5 ms.
RANGES = {
    "lumbar_extension": (-60, 25), "lumbar_bending": (-30, 30), "lumbar_rotation": (-40, 40),
    "hip_flexion": (-30, 120), "hip_adduction": (-45, 30), "hip_rotation": (-40, 45),
    "knee_flexion": (-5, 140), "ankle_dorsiflexion": (-45, 30), "subtalar_inversion": (-20, 25),
}
DAMPING = {"lumbar": 10.0, "hip": 10.0, "knee": 10.0, "ankle": 10.0, "subtalar": 10.0}


def _mirror(axis_right, side):
    """Axis of the left joint from the right one: reflection y -> -y of an axial vector."""
    ax, ay, az = axis_right
    return axis_right if side == "r" else (-ax, ay, -az)


def build() -> str:
    out = ['<?xml version="1.0"?>\n',
           "<!-- Generated by models/build_skeleton.py; edit that file, not this one. -->\n",
           "<!-- 21-DoF adult skeleton (1.75 m, 75 kg). Sources: de Leva 1996 J Biomech 29:1223 "
           "(segment parameters); Winter 2009 (standing heights); Bell et al. 1990 (hip joint "
           "centre); AAOS and OpenSim gait2392 (ranges of motion); Inman 1976 (subtalar axis); "
           "Vicon Plug-in-Gait (markers). -->\n",
           '<sdf version="1.9" xmlns:drake="http://drake.mit.edu">\n',
           '  <model name="skeleton">\n']
    # ---- pelvis: origin at the midpoint of the hip joint centres.
    m_pel = DE_LEVA["lower_trunk"]["m"] * MASS
    pel_com = (LUMBAR_X / 2, 0.0, L_LOWER * (1 - DE_LEVA["lower_trunk"]["com"] * 1e-2))
    pel_I = _seg_inertia("lower_trunk", L_LOWER, m_pel)
    hip_y = HJC[1]
    pel_vis = _visual("pelvis", (0.0, 0.0, 0.45 * L_LOWER),
                      f"<box><size>{_f(0.16 * S)} {_f(IAD + 0.02)} {_f(0.9 * L_LOWER)}</size></box>")
    out.append(_link("pelvis", (0.0, 0.0, HIP_H), _inertial(m_pel, pel_com, pel_I), pel_vis))
    # ---- trunk: lumbar chain pelvis -> lumbar_l1 -> lumbar_l2 -> torso.
    lumbar = (LUMBAR_X, 0.0, HIP_H + L_LOWER)
    m_hat, hat_com, hat_I = _hat()
    torso_vis = (_visual("trunk", (-LUMBAR_X, 0.0, (L_MIDDLE + L_UPPER) / 2),
                         f"<box><size>{_f(0.20 * S)} {_f(0.30 * S)} {_f(L_MIDDLE + L_UPPER)}</size></box>")
                 + _visual("head", (-LUMBAR_X, 0.0, L_MIDDLE + L_UPPER + 0.55 * L_HEAD),
                           f"<sphere><radius>{_f(0.105 * S)}</radius></sphere>"))
    for side in (1, -1):
        torso_vis += _visual(f"arm_{'l' if side > 0 else 'r'}",
                             (-LUMBAR_X, side * 0.19 * S, L_MIDDLE + L_UPPER - 0.33 * HEIGHT),
                             _capsule(0.04 * S, 0.55 * HEIGHT - 0.08 * S))
    out.append(_massless("lumbar_l1", lumbar))
    out.append(_massless("lumbar_l2", lumbar))
    out.append(_link("torso", lumbar, _inertial(m_hat, hat_com, hat_I), torso_vis))
    out.append(_joint("lumbar_extension", "pelvis", "lumbar_l1", (0, -1, 0),
                      *RANGES["lumbar_extension"], DAMPING["lumbar"]))
    out.append(_joint("lumbar_bending", "lumbar_l1", "lumbar_l2", (1, 0, 0),
                      *RANGES["lumbar_bending"], DAMPING["lumbar"]))
    out.append(_joint("lumbar_rotation", "lumbar_l2", "torso", (0, 0, 1),
                      *RANGES["lumbar_rotation"], DAMPING["lumbar"]))
    # ---- legs
    for side, sy in (("l", 1.0), ("r", -1.0)):
        hip = (0.0, sy * hip_y, HIP_H)
        knee = (0.0, sy * hip_y, HIP_H - L_THIGH)
        ankle = (0.0, sy * hip_y, ANKLE_H)
        m_th = DE_LEVA["thigh"]["m"] * MASS
        m_sh = DE_LEVA["shank"]["m"] * MASS
        m_ft = DE_LEVA["foot"]["m"] * MASS
        m_talus = 0.1 * m_ft  # the talus carries a tenth of the foot (gait2392: 0.1 of 1.35 kg)
        m_calcn = m_ft - m_talus
        L_foot = DE_LEVA["foot"]["L"] * 1e-3 * S
        heel_x = -0.20 * L_foot  # posterior heel relative to the malleoli
        out.append(_massless(f"hip_{side}_l1", hip))
        out.append(_massless(f"hip_{side}_l2", hip))
        out.append(_link(f"femur_{side}", hip,
                         _inertial(m_th, (0, 0, -L_THIGH * DE_LEVA["thigh"]["com"] * 1e-2),
                                   _seg_inertia("thigh", L_THIGH, m_th)),
                         _visual("thigh", (0, 0, -L_THIGH / 2), _capsule(0.06 * S, L_THIGH - 0.06 * S))))
        out.append(_link(f"tibia_{side}", knee,
                         _inertial(m_sh, (0, 0, -L_SHANK * DE_LEVA["shank"]["com"] * 1e-2),
                                   _seg_inertia("shank", L_SHANK, m_sh)),
                         _visual("shank", (0, 0, -L_SHANK / 2), _capsule(0.045 * S, L_SHANK - 0.05 * S))))
        out.append(_link(f"talus_{side}", ankle,
                         _inertial(m_talus, (0, 0, 0), (1e-4 * S**2, 1e-4 * S**2, 1e-4 * S**2))))
        foot_com = (heel_x + L_foot * DE_LEVA["foot"]["com"] * 1e-2, 0.0, -0.6 * ANKLE_H)
        foot_I = _seg_inertia("foot", L_foot, m_calcn)
        # the foot's long axis is x: de Leva's longitudinal radius applies about x
        foot_I = (foot_I[2], foot_I[1], foot_I[0])
        spheres = ""
        for name, (x, ymed, r) in FOOT_SPHERES.items():
            spheres += _collision_sphere(name, (x * S, -sy * ymed * S, -ANKLE_H + r * S), r * S)
        foot_vis = _visual("foot", (heel_x + L_foot / 2, 0, -0.5 * ANKLE_H),
                           f"<box><size>{_f(L_foot)} {_f(0.09 * S)} {_f(0.8 * ANKLE_H)}</size></box>")
        out.append(_link(f"calcn_{side}", ankle, _inertial(m_calcn, foot_com, foot_I),
                         foot_vis, spheres))
        axes = {
            "hip_flexion": (0, -1, 0), "hip_adduction": (1, 0, 0), "hip_rotation": (0, 0, 1),
            "knee_flexion": (0, 1, 0), "ankle_dorsiflexion": (0, -1, 0),
            "subtalar_inversion": (math.cos(math.radians(42)) * math.cos(math.radians(23)),
                                   math.cos(math.radians(42)) * math.sin(math.radians(23)),
                                   math.sin(math.radians(42))),
        }
        chain = [("hip_flexion", "pelvis", f"hip_{side}_l1", "hip"),
                 ("hip_adduction", f"hip_{side}_l1", f"hip_{side}_l2", "hip"),
                 ("hip_rotation", f"hip_{side}_l2", f"femur_{side}", "hip"),
                 ("knee_flexion", f"femur_{side}", f"tibia_{side}", "knee"),
                 ("ankle_dorsiflexion", f"tibia_{side}", f"talus_{side}", "ankle"),
                 ("subtalar_inversion", f"talus_{side}", f"calcn_{side}", "subtalar")]
        for jname, parent, child, group in chain:
            out.append(_joint(f"{jname}_{side}", parent, child, _mirror(axes[jname], side),
                              *RANGES[jname], DAMPING[group]))
    # ---- markers (Plug-in-Gait), in the parent body's frame
    asis = (-HJC[0], IAD / 2, -HJC[2])
    psis_x = asis[0] - 0.155 * S
    for side, sy in (("L", 1.0), ("R", -1.0)):
        s = side.lower()
        out.append(_frame(f"{side}ASI", "pelvis", (asis[0], sy * asis[1], asis[2])))
        out.append(_frame(f"{side}PSI", "pelvis", (psis_x, sy * 0.045 * S, asis[2] + 0.02 * S)))
        out.append(_frame(f"{side}THI", f"femur_{s}", (0.02 * S, sy * 0.075 * S, -0.6 * L_THIGH)))
        out.append(_frame(f"{side}KNE", f"femur_{s}", (0.0, sy * 0.05 * S, -L_THIGH)))
        out.append(_frame(f"{side}TIB", f"tibia_{s}", (0.02 * S, sy * 0.055 * S, -0.6 * L_SHANK)))
        out.append(_frame(f"{side}ANK", f"tibia_{s}", (0.0, sy * 0.035 * S, -L_SHANK)))
        out.append(_frame(f"{side}HEE", f"calcn_{s}", (heel_x - 0.01 * S, 0.0, -0.45 * ANKLE_H)))
        out.append(_frame(f"{side}TOE", f"calcn_{s}", (0.75 * L_foot + heel_x, -sy * 0.01 * S,
                                                       -0.45 * ANKLE_H)))
    trunk_x = -LUMBAR_X  # trunk midline relative to the lumbar joint
    out.append(_frame("C7", "torso", (trunk_x - 0.09 * S, 0.0, L_MIDDLE + L_UPPER)))
    out.append(_frame("T10", "torso", (trunk_x - 0.12 * S, 0.0, 0.55 * L_MIDDLE)))
    out.append(_frame("CLAV", "torso", (trunk_x + 0.08 * S, 0.0, L_MIDDLE + L_UPPER - 0.04 * S)))
    out.append(_frame("STRN", "torso", (trunk_x + 0.11 * S, 0.0, L_MIDDLE)))
    out.append("  </model>\n</sdf>\n")
    return "".join(out)


if __name__ == "__main__":
    text = build()
    # The original beside this script, and the copy shipped inside the package (the wheel's).
    for path in (Path(__file__).with_name("skeleton.sdf"),
                 Path(__file__).resolve().parent.parent / "gaitdrake" / "resources" / "skeleton.sdf"):
        path.write_text(text)
        print(f"wrote {path}")

"""`gaitdrake model info [--height M] [--mass KG] [--json]`."""
from __future__ import annotations

import json

# The skeleton (Drake) is imported when the command runs, not when `gaitdrake` builds its
# parser: every other subcommand would pay for it.


def register(sub) -> None:
    p = sub.add_parser("model", help="the skeleton model")
    msub = p.add_subparsers(dest="model_command", required=True)
    info = msub.add_parser("info", help="degrees of freedom, mass, markers and joints")
    info.add_argument("--height", type=float, default=1.75, help="subject height (m)")
    info.add_argument("--mass", type=float, default=75.0, help="subject mass (kg)")
    info.add_argument("--json", action="store_true", help="print JSON")
    info.set_defaults(func=_info)


def _info(args) -> int:
    from gaitdrake.body.skeleton import Subject, info

    d = info(Subject(height_m=args.height, mass_kg=args.mass))
    if args.json:
        print(json.dumps(d, indent=2))
        return 0
    print(f"skeleton: nq={d['nq']} nv={d['nv']} na={d['na']} bodies={d['num_bodies']}")
    print(f"subject: {d['height_m']:.2f} m, {d['mass_kg']:.1f} kg, standing COM "
          f"{d['standing_com_height_m']:.3f} m")
    print("markers: " + " ".join(d["markers"]))
    for j in d["joints"]:
        print(f"  {j['name']:22s} [{j['lower_deg']:6.1f}, {j['upper_deg']:6.1f}] deg"
              f"  |tau| <= {j['torque_limit_nm']:.0f} N m")
    return 0

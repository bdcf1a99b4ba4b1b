"""`make demo` (interim, until the VAE lands): the skeleton standing under joint PD and collapsing
without it, simulated by Drake, written to OUT/standing.npz and OUT/standing.png.

Run: python -m gaitdrake.demo --out runs/demo
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def simulate_hold(skeleton, seconds: float, kp: float) -> dict:
    """Simulate from the standing pose with explicit joint PD toward it (kp in N m/rad; the model's
    implicit joint damping supplies the D term). kp = 0 is a passive collapse.

    Returns t [T] (s), x [T, 42], u [T-1, 15] (N m), fz [T-1] total vertical contact force (N).
    """
    from tqdm import tqdm

    plant, diagram, L = skeleton.plant, skeleton.diagram, skeleton.layout
    ctx = diagram.CreateDefaultContext()
    pctx = plant.GetMyContextFromRoot(ctx)
    x0 = skeleton.standing_x()
    plant.SetPositionsAndVelocities(pctx, x0)
    q_ref = x0[L.joint_q]
    port = diagram.get_input_port(0)
    n = int(round(seconds / skeleton.dt))
    xs, us, fz = [x0], [], []
    for _ in tqdm(range(n), desc=f"hold kp={kp:g}", unit="step", leave=False):
        x = xs[-1]
        u = np.clip(kp * (q_ref - x[L.joint_q]), -skeleton.torque_limit, skeleton.torque_limit)
        port.FixValue(ctx, u)
        ctx.SetDiscreteState(diagram.EvalUniquePeriodicDiscreteUpdate(ctx).get_vector().value())
        contacts = plant.get_contact_results_output_port().Eval(pctx)
        fz.append(sum(-contacts.point_pair_contact_info(i).contact_force()[2]
                      for i in range(contacts.num_point_pair_contacts())))
        xs.append(plant.GetPositionsAndVelocities(pctx).copy())
        us.append(u)
    return {"t": np.arange(n + 1) * skeleton.dt, "x": np.array(xs), "u": np.array(us),
            "fz": np.array(fz)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/demo"))
    parser.add_argument("--seconds", type=float, default=2.0)
    args = parser.parse_args(argv)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .skeleton import load

    sk = load()
    args.out.mkdir(parents=True, exist_ok=True)
    hold = simulate_hold(sk, args.seconds, kp=3000.0)
    fall = simulate_hold(sk, args.seconds, kp=0.0)
    z = sk.layout.base_xyz_q[2]
    summary = {
        "hold_pelvis_drift_m": float(np.linalg.norm(hold["x"][-1, sk.layout.base_xyz_q]
                                                    - hold["x"][0, sk.layout.base_xyz_q])),
        "hold_mean_fz_over_weight": float(hold["fz"][-100:].mean() / sk.weight_n),
        "collapse_pelvis_drop_m": float(fall["x"][0, z] - fall["x"][-1, z]),
    }
    np.savez(args.out / "standing.npz", t=hold["t"], x_hold=hold["x"], x_collapse=fall["x"],
             dt=sk.dt, q_names=np.array(sk.layout.q_names))
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
    ax[0].plot(hold["t"], hold["x"][:, z], label="held (PD kp=3000)")
    ax[0].plot(fall["t"], fall["x"][:, z], label="passive collapse")
    ax[0].set(xlabel="time (s)", ylabel="pelvis height (m)")
    ax[0].legend()
    ax[1].plot(hold["t"][1:], hold["fz"] / sk.weight_n)
    ax[1].set(xlabel="time (s)", ylabel="vertical contact force (BW)")
    fig.tight_layout()
    fig.savefig(args.out / "standing.png", dpi=120)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    print(f"wrote {args.out}/standing.npz, standing.png, summary.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())

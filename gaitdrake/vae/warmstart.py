"""Warm start of the physics VAE by imitating trajectory-optimisation fits (gaitdrake.track.shooting).

Before the ELBO training, K training windows are tracked (states s_t and torques u_t whose
simulation reproduces each window's markers), and the encoder, initializer and controller are
fitted to them by supervised learning, with no simulation in the loop:

    z = μ(x_w) + σ(x_w) ε                                  on a sub-window w of a tracked window
    L = mean ((q̂₀ − q₀)² + (0.1 (v̂₀ − v₀))²)              initializer, joints and pelvis attitude
      + mean ((f_ctrl(s_t, z, t) − u_t) / τ_max)²          controller on the tracked states
      + w_kl · KL(q(z|x_w) ‖ N(0, I)) / z_dim

Teacher forcing (the controller sees the tracked states, not its own) makes this cheap: an
imitation step costs milliseconds against seconds for an ELBO step through the simulator. The
policy is then only as good as open-loop replay of the tracked torques near the tracked states;
the ELBO training that follows corrects it in closed loop.

Tracking is the expensive part (tens of seconds per 100-frame window on one core), so the
windows are tracked by `workers` processes in parallel and cached in an .npz keyed on the
window data, the tracking config and the simulated subject: a resumed or repeated run reuses them.
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from gaitdrake.errors import ConfigError
from gaitdrake.vae.loss import kl_normal


@dataclass(frozen=True)
class WarmStartConfig:
    """[warm_start] table of a run config.

    windows: training windows to track and imitate (0 = no warm start).
    length: frames per tracked window (5 ms each); sub_length: frames per imitation sample (a
        sub-window starting at any frame of a tracked window; 0 = the first curriculum stage's).
    track_iterations: Levenberg-Marquardt iterations per tracking window (gaitdrake.track.shooting).
    steps, batch_size, lr: imitation optimisation (Adam); w_kl: weight of the KL term.
    noise_q (rad), noise_v (rad/s), feedback_kp (N m/rad, strongest joint): the controller also
        learns from states perturbed off the tracked ones, with the torque of a joint-space
        corrective expert u* + k_p (q* − q̃) as target (0 noise = plain teacher forcing).
    workers: tracking processes (None = one per core).
    cache_dir: where tracked windows are cached ("" = RUN_DIR/warm_start).
    """

    windows: int = 0
    length: int = 100
    sub_length: int = 0
    track_iterations: int = 15
    steps: int = 1500
    batch_size: int = 32
    lr: float = 3e-3
    w_kl: float = 1e-3
    noise_q: float = 0.05
    noise_v: float = 0.5
    feedback_kp: float = 2000.0
    workers: int | None = None
    cache_dir: str = ""

    def __post_init__(self):
        if self.windows < 0 or self.length < 3 or self.sub_length < 0 or self.steps < 0:
            raise ConfigError("warm_start: windows, sub_length and steps must be >= 0, length >= 3")
        if self.sub_length > self.length:
            raise ConfigError(f"warm_start.sub_length {self.sub_length} exceeds length {self.length}")
        if self.batch_size < 1 or not self.lr > 0 or not self.w_kl >= 0:
            raise ConfigError("warm_start: batch_size >= 1, lr > 0 and w_kl >= 0 are required")


# ------------------------------------------------------------------------ tracking the windows

_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _track_job(args):
    """Worker: track one window with its own in-process physics. args = ((height, mass), dt,
    iterations, x [T, 20, 3] (m, NaN where masked), mask [T, 20]) -> (states [T, 42],
    torques [T−1, 15], marker RMSE (m))."""
    from gaitdrake.physics.bridge import Physics
    from gaitdrake.body.skeleton import MARKERS, Subject
    from gaitdrake.track.shooting import TrackConfig, track_markers

    (height, mass), dt, iterations, x, mask = args
    torch.set_num_threads(1)
    with Physics(Subject(height, mass), dt, workers=0) as ph:
        res = track_markers(x, mask, MARKERS, physics=ph, config=TrackConfig(iterations=iterations))
    return res.rollout.x, res.rollout.u, res.marker_rmse_m


def _digest(items, cfg) -> str:
    """Cache key of tracked windows: subject, time step, tracking config and the window data."""
    from gaitdrake.track.shooting import TrackConfig

    h = hashlib.sha256()
    h.update(json.dumps([cfg.model.height_m, cfg.model.mass_kg, cfg.model.dt]).encode())
    h.update(repr(TrackConfig(iterations=cfg.warm_start.track_iterations)).encode())
    for x, mask in items:
        h.update(np.nan_to_num(x, nan=1e9).tobytes())
        h.update(mask.tobytes())
    return h.hexdigest()[:16]


def tracked_windows(train_set: list, cfg, cache_dir: Path, progress: bool = True) -> dict:
    """Track cfg.warm_start.windows training windows (seeded choice) of cfg.warm_start.length.

    Returns dict(items: the dataset items [K], states [K, T, 42], torques [K, T−1, 15],
    rmse_cm [K], seconds (wall time the tracking took, also when read from the cache), cached).
    """
    from concurrent.futures import ProcessPoolExecutor
    import multiprocessing as mp

    from tqdm import tqdm

    from gaitdrake.vae.train import windows

    ws = cfg.warm_start
    ds = windows(train_set, ws.length, cfg, ws.windows, cfg.seed)
    if len(ds) == 0:
        raise ValueError(f"warm_start: no training window of {ws.length} frames")
    items = [ds[i] for i in range(len(ds))]
    data = [(torch.where(it["mask"][..., None], it["x"], torch.nan).numpy(), it["mask"].numpy())
            for it in items]
    path = Path(cache_dir) / f"tracked_{_digest(data, cfg)}.npz"
    if path.exists():
        z = np.load(path)
        return dict(items=items, states=z["states"], torques=z["torques"],
                    rmse_cm=z["rmse_cm"], seconds=float(z["seconds"]), cached=True)
    workers = ws.workers if ws.workers is not None else (os.cpu_count() or 1)
    workers = max(1, min(workers, len(data)))
    t0 = time.perf_counter()
    args = [((cfg.model.height_m, cfg.model.mass_kg), cfg.model.dt, ws.track_iterations, x, m)
            for x, m in data]
    results = []
    bar = tqdm(total=len(data), desc="warm start: tracking", unit="window", disable=not progress)
    # one thread per process: BLAS and OpenMP pools in each of `workers` processes would
    # oversubscribe the cores (measured: two busy threads per tracking process on 2 cores).
    # The variables must be set before a child imports numpy, i.e. in the environment it inherits.
    saved = {k: os.environ.get(k) for k in _THREAD_VARS}
    os.environ.update({k: "1" for k in _THREAD_VARS})
    try:
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
            for res in pool.map(_track_job, args):  # in order; one window per job
                results.append(res)
                bar.update(1)
                bar.set_postfix(rmse=f"{100 * res[2]:.2f}cm")
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    bar.close()
    states = np.stack([r[0] for r in results])
    torques = np.stack([r[1] for r in results])
    rmse_cm = 100 * np.array([r[2] for r in results])
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    seconds = time.perf_counter() - t0
    np.savez(tmp, states=states, torques=torques, rmse_cm=rmse_cm, seconds=seconds)
    os.replace(tmp, path)
    return dict(items=items, states=states, torques=torques, rmse_cm=rmse_cm, seconds=seconds,
                cached=False)


# -------------------------------------------------------------------------------- imitation

def _perturbed(model, states, torques, generator, noise_q: float, noise_v: float, kp: float):
    """States off the tracked trajectory and the torques a corrective expert would apply there.

    Joint angles and joint rates of states[:, 1:] are perturbed by Gaussian noise of sd up to
    noise_q (rad) and noise_v (rad/s) (a per-window scale drawn in [0, 1]), and the target
    torque becomes u* + k_p (q* − q̃), clipped to the limits, with k_p = kp · τ_max,j / max τ_max
    (the gain scaling of the model's "pd" controller). The first state stays exact
    (it is the initializer's target). Returns (states, torques) of the same shapes.
    """
    L = model.skeleton.layout
    B, T = states.shape[:2]
    tau = model.controller.tau
    scale = torch.rand(B, 1, 1, generator=generator, dtype=states.dtype)
    dq = noise_q * scale * torch.randn(B, T, 15, generator=generator, dtype=states.dtype)
    dv = noise_v * scale * torch.randn(B, T, 15, generator=generator, dtype=states.dtype)
    dq[:, 0], dv[:, 0] = 0.0, 0.0
    out = states.clone()
    out[..., L.joint_q] += dq
    out[..., L.nq + L.joint_v] += dv
    k = kp * tau / tau.max()
    target = torch.maximum(torch.minimum(torques - k * dq[:, :-1], tau), -tau)
    return out, target


def imitation_loss(model, batch: dict, states: torch.Tensor, torques: torch.Tensor,
                   w_kl: float, eps: torch.Tensor, noise=None) -> tuple[torch.Tensor, dict]:
    """batch: x, xdot [B, T, M, 3], mask [B, T, M] (+ condition fields) of sub-windows;
    states [B, T, 42], torques [B, T−1, 15] the tracked trajectory on them; eps [B, z_dim];
    noise: None, or (torch.Generator, noise_q, noise_v, kp) to imitate a corrective expert off
    the trajectory (see _perturbed). Returns (loss, terms) as in the module docstring."""
    L = model.skeleton.layout
    if noise is not None:
        states, torques = _perturbed(model, states, torques, *noise)
    c = model.condition(batch)
    mu, logvar = model.encode(batch["x"], batch["xdot"], batch["mask"], c)
    z = model.reparameterize(mu, logvar, eps)
    s0 = model.initializer(z, c)
    rot = np.concatenate([L.joint_q, L.base_rpy_q])
    init_q = ((s0[:, rot] - states[:, 0, rot]) ** 2).mean()
    init_v = ((0.1 * (s0[:, L.nq:] - states[:, 0, L.nq:])) ** 2).mean()
    B, T = states.shape[:2]
    t = (torch.arange(T - 1, dtype=torch.float64) * model.cfg.dt).repeat(B)
    rep = lambda a: a.repeat_interleave(T - 1, dim=0) if a is not None else None
    u = model.controller(states[:, :-1].reshape(-1, L.nx), rep(z), t, rep(c))
    ctrl = (((u - torques.reshape(-1, L.nu)) / model.controller.tau) ** 2).mean()
    kl = kl_normal(mu, logvar).mean() / mu.shape[1]
    loss = init_q + init_v + ctrl + w_kl * kl
    terms = {"imitation_loss": loss, "init_q_rad2": init_q, "init_v": init_v,
             "ctrl_torque_rel2": ctrl, "kl": kl}
    return loss, {k: float(v.detach()) for k, v in terms.items()}


def _sub_batch(tracked: dict, pairs, sub: int):
    """Sub-windows (window k, first frame s) of `sub` frames -> (batch dict, states, torques)."""
    from gaitdrake.vae.train import collate

    items, S, U = [], [], []
    for k, s in pairs:
        it = tracked["items"][k]
        sl = slice(s, s + sub)
        items.append({**{f: it[f][sl] for f in ("x", "xdot", "mask", "xdot_mask")},
                      "cadence": it["cadence"], "speed": it["speed"]})
        S.append(tracked["states"][k, sl])
        U.append(tracked["torques"][k, s:s + sub - 1])
    return collate(items), torch.from_numpy(np.stack(S)), torch.from_numpy(np.stack(U))


def imitate(model, tracked: dict, cfg, progress: bool = True) -> list[dict]:
    """Fit the model to the tracked windows (Adam, seeded); returns the per-step terms."""
    from tqdm import tqdm

    ws = cfg.warm_start
    sub = ws.sub_length or cfg.train.stages[0].length
    K, T = tracked["states"].shape[:2]
    rng = np.random.default_rng(cfg.seed + 7)
    gen = torch.Generator().manual_seed(cfg.seed + 7)
    params = list(model.encoder.parameters()) + list(model.initializer.parameters()) + \
        list(model.controller.parameters())
    opt = torch.optim.Adam(params, lr=ws.lr)
    noise = (gen, ws.noise_q, ws.noise_v, ws.feedback_kp) if ws.noise_q or ws.noise_v else None
    log = []
    model.train()
    for step in tqdm(range(ws.steps), desc="warm start: imitation", disable=not progress):
        pairs = list(zip(rng.integers(0, K, ws.batch_size), rng.integers(0, T - sub + 1, ws.batch_size)))
        batch, S, U = _sub_batch(tracked, pairs, sub)
        eps = torch.randn(len(pairs), model.cfg.z_dim, generator=gen)
        loss, terms = imitation_loss(model, batch, S, U, ws.w_kl, eps, noise)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.train.grad_clip)
        opt.step()
        log.append({"step": step, **terms})
    return log


def warm_start(model, cfg, train_set: list, out_dir: Path, progress: bool = True) -> dict:
    """Track, then imitate (cfg is a validated RunConfig of a physics model). Returns the
    metrics.jsonl record (kind "warm_start"; the trainer adds iteration and seconds):
    `track_seconds` is what tracking cost when it was done, also when `track_cached`, so that a
    comparison of training time can count it."""
    cache = Path(cfg.warm_start.cache_dir) if cfg.warm_start.cache_dir else Path(out_dir) / "warm_start"
    tracked = tracked_windows(train_set, cfg, cache, progress)
    t1 = time.perf_counter()
    log = imitate(model, tracked, cfg, progress)
    first, last = (log[0], log[-1]) if log else ({}, {})
    return {"kind": "warm_start", "windows": int(len(tracked["rmse_cm"])),
            "track_rmse_cm_mean": float(np.mean(tracked["rmse_cm"])),
            "track_seconds": round(tracked["seconds"], 1), "track_cached": tracked["cached"],
            "imitation_seconds": round(time.perf_counter() - t1, 1),
            "imitation_loss_first": first.get("imitation_loss"),
            "imitation_loss_last": last.get("imitation_loss"),
            "ctrl_torque_rel2_last": last.get("ctrl_torque_rel2"),
            "init_q_rad2_last": last.get("init_q_rad2"),
            "config": asdict(cfg.warm_start)}

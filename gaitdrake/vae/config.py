"""Run configuration: frozen dataclasses loaded from TOML (tomllib). A checkpoint stores its config.

A run file has the top-level key `seed` and the tables [data], [model], [loss], [train] (with
[[train.stages]] for the curriculum). Unknown keys are errors (ConfigError naming the key), so a
typo cannot silently fall back to a default. `ModelConfig` lives in gaitdrake.vae.model (the model
file is self-contained); this module assembles the whole run.
"""
from __future__ import annotations

import dataclasses
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path

from gaitdrake.errors import ConfigError
from gaitdrake.vae.model import ModelConfig
from gaitdrake.vae.warmstart import WarmStartConfig


@dataclass(frozen=True)
class DataConfig:
    """Where training data comes from and how it is cut.

    source: "synth" (the built-in corpus, gaitdrake.data.synth.default_corpus) or "files" (`paths`,
        read by gaitdrake.io.mocap.read_trials). split: train/val/test fractions by subject.
    stride: window stride in frames (0 = the window length, no overlap).
    max_windows: cap on windows per split after a seeded shuffle (0 = all), keeps demos short.
    """

    source: str = "synth"
    paths: tuple[str, ...] = ()
    split: tuple[float, float, float] = (0.7, 0.15, 0.15)
    split_seed: int = 0
    stride: int = 0
    max_windows: int = 0
    cache_dir: str = ""


@dataclass(frozen=True)
class LossConfig:
    """ELBO and regulariser weights.

    sigma_x (m), sigma_xdot (m/s): fixed observation noise of the Gaussian likelihood when
        `learn_sigma` is false; otherwise the initial value of a learned per-quantity log σ.
    kl_weight: weight on KL(q(z|x) || N(0, I)), reached linearly over `kl_warmup` iterations.
    w_limit: joint-limit violation (rad²), w_power: mean |τ·q̇| (W, divided by body weight·1 m/s),
    w_dtorque: squared torque differences between steps, normalised by the torque limits.
    w_vgrf: squared excess of the total vertical ground reaction over `vgrf_max` body weights
        (from the simulated centre of mass; gaitdrake.vae.loss). 0 turns it off.
    """

    sigma_x: float = 0.01
    sigma_xdot: float = 0.1
    learn_sigma: bool = False
    kl_weight: float = 1.0
    kl_warmup: int = 0
    w_limit: float = 10.0
    w_power: float = 1e-3
    w_dtorque: float = 1e-2
    w_vgrf: float = 0.0
    vgrf_max: float = 1.3


@dataclass(frozen=True)
class Stage:
    """One curriculum stage: windows of `length` frames (length − 1 simulator steps) for `epochs`."""

    length: int
    epochs: int


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation. batch_size is the global batch (split across torch.distributed ranks).

    batches_per_epoch: 0 = a full pass over the training windows, else a cap.
    workers: processes sharing the physics, this one and workers - 1 worker processes
        (None = one per core, 0 or 1 = this process alone; gaitdrake.physics.bridge.Physics).
    budget_seconds: stop after the epoch in which this wall time is exceeded (0 = no limit).
    val_windows / test_windows: cap on windows scored per validation / final test (0 = all).
    record_every: every this many epochs, write recordings/epoch_NNN.rrd (Rerun) of the first
    validation reconstructions with the loss curves so far (0 = only the final recording).
    lr_schedule: "constant", or "cosine": lr · (f + (1 − f)(1 + cos(π i / N)) / 2) at iteration
    i of the N the curriculum plans, f = lr_final (a fraction of lr). A function of the
    iteration only, so resuming continues it exactly; a run stopped early by budget_seconds
    ends before the schedule does.
    init_from: a run folder (or its checkpoint.pt) whose model weights a new run starts from
    (fine-tuning: e.g. longer windows or other data); its model config must equal this one.
    The optimizer, schedule and curriculum start afresh. "" = random initialisation.
    spike_factor: skip an update whose gradient norm (before clipping) exceeds spike_factor ×
    the median of the last spike_window norms (needs 5 or more; 0 = off). Every norm enters
    that history, applied or not, so a lasting change of scale (a longer curriculum stage) is
    followed after about spike_window / 2 iterations instead of stalling training.
    rewind_after: after this many consecutive iterations whose simulation diverged (no update
    is possible), restore the model and optimizer of the last validation whose windows all
    simulated, and scale the learning rate by rewind_lr_factor from then on (0 = off). Without
    it a policy that diverges on every batch can never change again.
    """

    stages: tuple[Stage, ...] = (Stage(20, 2), Stage(50, 2), Stage(100, 2))
    batch_size: int = 8
    lr: float = 1e-3
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    batches_per_epoch: int = 0
    workers: int | None = None
    budget_seconds: float = 0.0
    val_windows: int = 0
    test_windows: int = 0
    eval_length: int = 100
    record_every: int = 0
    lr_schedule: str = "constant"
    lr_final: float = 0.1
    init_from: str = ""
    spike_factor: float = 0.0
    spike_window: int = 20
    rewind_after: int = 25
    rewind_lr_factor: float = 0.5


@dataclass(frozen=True)
class RunConfig:
    seed: int = 0
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    warm_start: WarmStartConfig = field(default_factory=WarmStartConfig)


def _build(cls, d: dict, where: str):
    """Instantiate dataclass `cls` from dict `d`, checking keys and converting lists to tuples."""
    if not isinstance(d, dict):
        raise ConfigError(f"[{where}] must be a table, got {type(d).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ConfigError(f"unknown key(s) {unknown} in [{where}]; known: {sorted(names)}")
    kw = {}
    for k, v in d.items():
        hint = hints[k]
        key = f"{where}.{k}" if where else k
        if dataclasses.is_dataclass(hint):
            kw[k] = _build(hint, v, key)
        elif k == "stages":
            if not isinstance(v, list) or not v:
                raise ConfigError(f"{key} must be a non-empty array of tables")
            kw[k] = tuple(_build(Stage, s, f"{key}[{i}]") for i, s in enumerate(v))
        elif isinstance(v, list):
            kw[k] = tuple(v)
        else:
            kw[k] = v
    try:
        return cls(**kw)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"[{where}]: {e}") from None


def from_dict(d: dict) -> RunConfig:
    """RunConfig from a nested dict (TOML document or a checkpoint's stored config)."""
    cfg = _build(RunConfig, d, "")
    validate(cfg)
    return cfg


def to_dict(cfg) -> dict:
    """Nested plain dict (tuples as lists, None values dropped: TOML has no null)."""
    def clean(v):
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items() if x is not None}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v
    return clean(dataclasses.asdict(cfg))


def load(path: str | Path) -> RunConfig:
    """Read a run configuration from TOML file `path`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such config file")
    try:
        d = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: invalid TOML ({e})") from None
    try:
        return from_dict(d)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


def dumps(cfg: RunConfig) -> str:
    """TOML text of `cfg` (written into each run folder as config.toml)."""
    d = to_dict(cfg)
    lines = [f"seed = {d.pop('seed')}"]
    for table, body in d.items():
        stages = body.pop("stages", None)
        lines.append(f"\n[{table}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in body.items()]
        for s in stages or ():
            lines.append(f"\n[[{table}.stages]]")
            lines += [f"{k} = {_toml_value(v)}" for k, v in s.items()]
    return "\n".join(lines) + "\n"


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def validate(cfg: RunConfig) -> None:
    """Raise ConfigError on values that would fail later and less clearly."""
    if cfg.data.source not in ("synth", "files"):
        raise ConfigError(f"data.source must be 'synth' or 'files', got {cfg.data.source!r}")
    if cfg.data.source == "files" and not cfg.data.paths:
        raise ConfigError("data.paths is empty but data.source = 'files'")
    if len(cfg.data.split) != 3 or abs(sum(cfg.data.split) - 1) > 1e-6:
        raise ConfigError(f"data.split must be three fractions summing to 1, got {cfg.data.split}")
    if cfg.model.kind not in ("physics", "kinematic"):
        raise ConfigError(f"model.kind must be 'physics' or 'kinematic', got {cfg.model.kind!r}")
    if cfg.model.controller not in ("pd", "mlp"):
        raise ConfigError(f"model.controller must be 'pd' or 'mlp', got {cfg.model.controller!r}")
    if cfg.model.scaling not in ("fit", "translation"):
        raise ConfigError(f"model.scaling must be 'fit' or 'translation', got {cfg.model.scaling!r}")
    if cfg.model.clock not in ("none", "latent", "cadence"):
        raise ConfigError(f"model.clock must be 'none', 'latent' or 'cadence', got {cfg.model.clock!r}")
    if cfg.model.clock == "cadence" and "cadence" not in cfg.model.condition:
        raise ConfigError("model.clock = 'cadence' needs 'cadence' in model.condition")
    if cfg.model.clock_harmonics < 1 or cfg.model.clock_cadence <= 0:
        raise ConfigError("model.clock_harmonics must be >= 1 and model.clock_cadence > 0")
    n = len(cfg.model.condition)
    if len(cfg.model.condition_mean) != n or len(cfg.model.condition_scale) != n:
        raise ConfigError(f"model.condition {cfg.model.condition} needs one condition_mean and "
                          "one condition_scale per name")
    for s in cfg.train.stages:
        if s.length < 3 or s.epochs < 1:
            raise ConfigError(f"train.stages: length must be >= 3 and epochs >= 1, got {s}")
    if cfg.train.batch_size < 1 or cfg.train.lr <= 0:
        raise ConfigError("train.batch_size must be >= 1 and train.lr > 0")
    if cfg.train.lr_schedule not in ("constant", "cosine"):
        raise ConfigError(f"train.lr_schedule must be 'constant' or 'cosine', got {cfg.train.lr_schedule!r}")
    if not 0.0 <= cfg.train.lr_final <= 1.0:
        raise ConfigError(f"train.lr_final must be a fraction in [0, 1], got {cfg.train.lr_final}")
    if cfg.train.spike_factor and not cfg.train.spike_factor > 1.0:
        raise ConfigError(f"train.spike_factor must be 0 (off) or > 1, got {cfg.train.spike_factor}")
    if cfg.train.rewind_after < 0:
        raise ConfigError(f"train.rewind_after must be >= 0 (0 = off), got {cfg.train.rewind_after}")
    if not 0.0 < cfg.train.rewind_lr_factor <= 1.0:
        raise ConfigError(f"train.rewind_lr_factor must be in (0, 1], got {cfg.train.rewind_lr_factor}")
    if cfg.train.spike_window < 5:
        raise ConfigError(f"train.spike_window must be >= 5, got {cfg.train.spike_window}")
    if cfg.warm_start.windows and cfg.train.init_from:
        raise ConfigError("train.init_from and warm_start.windows exclude each other: both set "
                          "the initial weights")
    if cfg.warm_start.windows and cfg.model.kind != "physics":
        raise ConfigError("warm_start.windows > 0 needs model.kind = 'physics' (it imitates "
                          "tracked torques)")
    if cfg.loss.sigma_x <= 0 or cfg.loss.sigma_xdot <= 0:
        raise ConfigError("loss.sigma_x and loss.sigma_xdot must be positive")
    for name in ("w_limit", "w_power", "w_dtorque", "w_vgrf"):
        if getattr(cfg.loss, name) < 0:
            raise ConfigError(f"loss.{name} must be >= 0, got {getattr(cfg.loss, name)}")
    if cfg.loss.vgrf_max <= 0:
        raise ConfigError(f"loss.vgrf_max must be positive (body weights), got {cfg.loss.vgrf_max}")

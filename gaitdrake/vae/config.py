"""Run configuration: frozen dataclasses read from TOML, every key checked at load.

A run file has the top-level keys `seed` and `base` and the tables [data], [model], [loss] and
[train] (with [[train.stages]], the curriculum). A checkpoint stores its config as a dict.

Inheritance: `base = "FILE.toml"` starts from another run file, looked up next to the including
file, else among the configs shipped in the package (gaitdrake/resources/configs/, e.g.
"demo.toml"). Tables merge key by key, the including file's keys winning; arrays (the
stages) are replaced whole. A base may have a base; a cycle is an error naming the files.

Checking: each key's type and range is declared beside its field (`_key`), cross-key rules are
in `validate`. A bad value raises ConfigError in one line that names the file that set the key,
its table, the key and what was expected; unknown keys are errors too, so a typo cannot fall
back to a default. This module does not import torch.
"""
from __future__ import annotations

import dataclasses
import math
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

from gaitdrake import resources
from gaitdrake.errors import ConfigError


_RANGE = re.compile(r"(?P<each>each )?(?:(?P<op>>=|>|<=|<) (?P<x>\S+)"
                    r"|in (?P<open>[\[(])(?P<lo>[^,]+), (?P<hi>[^\])]+)(?P<close>[\])]))")


def _key(default, rule: str | tuple | None = None):
    """A config field and its rule: a tuple of the allowed values, or a range in words, "> 0",
    ">= 1", "in [0, 1)", prefixed "each " for every element of an array. The words are also
    what an error message says was expected."""
    if isinstance(rule, tuple):
        return field(default=default, metadata={"one_of": rule})
    if rule is None:
        return field(default=default)
    m = _RANGE.fullmatch(rule)
    if m["op"]:
        bounds = {{">=": "ge", ">": "gt", "<=": "le", "<": "lt"}[m["op"]]: float(m["x"])}
    else:
        bounds = {"ge" if m["open"] == "[" else "gt": float(m["lo"]),
                  "le" if m["close"] == "]" else "lt": float(m["hi"])}
    bounds["text"] = rule.removeprefix("each ")
    return field(default=default, metadata={"each": bounds} if m["each"] else bounds)


@dataclass(frozen=True)
class DataConfig:
    """Where training data comes from and how it is cut.

    source: "synth" (the built-in corpus, gaitdrake.data.synth.default_corpus) or "files" (`paths`,
        read by gaitdrake.io.mocap.read_trials). split: train/val/test fractions by subject.
    stride: window stride in frames (0 = the window length, no overlap).
    cache_dir: where the built-in corpus is written as C3D once and read back ("" = in memory).
    """

    source: str = _key("synth", ("synth", "files"))
    paths: tuple[str, ...] = ()
    split: tuple[float, float, float] = _key((0.7, 0.15, 0.15), "each in [0, 1]")
    split_seed: int = _key(0, ">= 0")
    stride: int = _key(0, ">= 0")
    cache_dir: str = ""


@dataclass(frozen=True)
class ModelConfig:
    """The VAE (gaitdrake.vae.model). kind: "physics" | "kinematic"; controller: "mlp" | "pd".

    z_dim: latent size. d_model/n_heads/n_layers/d_ff/dropout: encoder. hidden/depth: MLPs.
    t_freqs, t_period_min/max (s): sinusoidal features of time for the decoder.
    kp (N m/rad): PD gain of the strongest joint (others ∝ their torque limit); kd (N m s/rad):
        explicit damping on top of the model's implicit 10 N m s/rad. ff_fraction: bound of the
        feedforward torque as a fraction of each joint's limit.
    init_rpy_max (rad), init_qd_max (rad/s), init_w_max (rad/s), init_v_max (m/s) [x, y, z],
        init_clearance_max (m): bounds of the initial state around standing.
    condition: names of batch fields used as condition (e.g. ("cadence",)), standardised by
        condition_mean / condition_scale.
    scaling: "fit" (α, β, γ by gaitdrake.body.scaling) or "translation" (γ only, α = β = 1).
    clock: "none" | "cadence" (the controller's gait clock at the conditioned cadence);
        clock_harmonics: harmonics of its gait phase.
    height_m, mass_kg, dt (s): the simulated subject and time step.
    """

    kind: str = _key("physics", ("physics", "kinematic"))
    controller: str = _key("mlp", ("mlp", "pd"))
    z_dim: int = _key(8, ">= 1")

    # the encoder
    d_model: int = _key(64, ">= 1")
    n_heads: int = _key(4, ">= 1")
    n_layers: int = _key(2, ">= 1")
    d_ff: int = _key(128, ">= 1")
    dropout: float = _key(0.0, "in [0, 1)")

    # the decoder's networks and their time features
    hidden: int = _key(128, ">= 1")
    depth: int = _key(2, ">= 0")
    t_freqs: int = _key(6, ">= 1")
    t_period_min: float = _key(0.25, "> 0")
    t_period_max: float = _key(4.0, "> 0")

    # the controller's gains and the bounds of the initial state
    kp: float = _key(2000.0, ">= 0")
    kd: float = _key(0.0, ">= 0")
    ff_fraction: float = _key(0.3, "in [0, 1]")
    init_rpy_max: float = _key(0.3, ">= 0")
    init_qd_max: float = _key(3.0, ">= 0")
    init_w_max: float = _key(1.0, ">= 0")
    init_v_max: tuple[float, float, float] = _key((2.0, 0.5, 0.5), "each >= 0")
    init_clearance_max: float = _key(0.02, ">= 0")

    # the condition, the gait clock, the scaling fit
    condition: tuple[str, ...] = ()
    condition_mean: tuple[float, ...] = ()
    condition_scale: tuple[float, ...] = _key((), "each > 0")
    clock: str = _key("none", ("none", "cadence"))
    clock_harmonics: int = _key(3, ">= 1")
    scaling: str = _key("fit", ("fit", "translation"))

    # the simulated subject and time step
    height_m: float = _key(1.75, "> 0")
    mass_kg: float = _key(75.0, "> 0")
    dt: float = _key(0.005, "> 0")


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

    sigma_x: float = _key(0.01, "> 0")
    sigma_xdot: float = _key(0.1, "> 0")
    kl_weight: float = _key(1.0, ">= 0")
    kl_warmup: int = _key(0, ">= 0")
    w_limit: float = _key(10.0, ">= 0")
    w_power: float = _key(1e-3, ">= 0")
    w_dtorque: float = _key(1e-2, ">= 0")
    w_vgrf: float = _key(0.0, ">= 0")
    vgrf_max: float = _key(1.3, "> 0")
    learn_sigma: bool = False


@dataclass(frozen=True)
class Stage:
    """One curriculum stage: windows of `length` frames (length − 1 simulator steps) for `epochs`."""

    length: int = _key(dataclasses.MISSING, ">= 3")
    epochs: int = _key(dataclasses.MISSING, ">= 1")


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation. batch_size is the global batch (split across torch.distributed ranks).

    batches_per_epoch: 0 = a full pass over the training windows, else a cap.
    workers: processes sharing the physics, this one and workers - 1 worker processes
        (unset = one per core, 0 or 1 = this process alone; gaitdrake.physics.bridge.Physics).
    budget_seconds: stop after the epoch in which this wall time is exceeded (0 = no limit).
    val_windows / test_windows: cap on windows scored per validation / final test (0 = all).
    eval_length: frames per validation and test window.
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
        that history, applied or not, so a lasting change of scale (a longer curriculum stage)
        is followed after about spike_window / 2 iterations instead of stalling training.
    rewind_after: after this many consecutive iterations whose simulation diverged (no update
        is possible), restore the model and optimizer of the last validation whose windows all
        simulated, and scale the learning rate by rewind_lr_factor from then on (0 = off).
        Without it a policy that diverges on every batch can never change again.
    """

    stages: tuple[Stage, ...] = (Stage(20, 2), Stage(50, 2), Stage(100, 2))
    batch_size: int = _key(8, ">= 1")
    lr: float = _key(1e-3, "> 0")
    lr_schedule: str = _key("constant", ("constant", "cosine"))
    lr_final: float = _key(0.1, "in [0, 1]")
    weight_decay: float = _key(0.0, ">= 0")
    grad_clip: float = _key(1.0, "> 0")
    batches_per_epoch: int = _key(0, ">= 0")
    workers: int | None = _key(None, ">= 0")
    budget_seconds: float = _key(0.0, ">= 0")
    val_windows: int = _key(0, ">= 0")
    test_windows: int = _key(0, ">= 0")
    eval_length: int = _key(100, ">= 3")
    record_every: int = _key(0, ">= 0")
    spike_factor: float = _key(0.0, ">= 0")
    spike_window: int = _key(20, ">= 5")
    rewind_after: int = _key(25, ">= 0")
    rewind_lr_factor: float = _key(0.5, "in (0, 1]")
    init_from: str = ""


@dataclass(frozen=True)
class RunConfig:
    """A whole run: `seed` (of the weights, the data order and the noise) and the four tables."""

    seed: int = _key(0, ">= 0")
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


# ------------------------------------------------------------------------- checking values

def _error(path: tuple, message: str) -> ConfigError:
    """ConfigError whose `.key` is the path of the key at fault (the loader adds the file that
    set it)."""
    err = ConfigError(message)
    err.key = path
    return err


def _invalid(path: tuple, value, expected: str) -> ConfigError:
    """`[table] key = value: expected ...`"""
    return _error(path, f"{_where(path)} = {_show(value)}: expected {expected}")


def _where(path: tuple) -> str:
    """("train", "stages", 1, "length") -> "[train] stages[1].length"; ("seed",) -> "seed"."""
    if not path:
        return "the config"
    head, rest = (path[0], path[1:]) if len(path) > 1 else (None, path)
    name = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in rest).lstrip(".")
    return f"[{head}] {name}" if head else name


def _show(value) -> str:
    if isinstance(value, dict):
        return "a table"
    text = _toml_value(value) if isinstance(value, (bool, str, int, float, list, tuple)) else repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


_NOUNS = {bool: ("true or false", "booleans"), int: ("an integer", "integers"),
          float: ("a number", "numbers"), str: ("a string", "strings")}


def _describe(hint, rule: dict) -> str:
    """What a field takes, in words: "a number > 0", "one of "mlp", "pd"", ..."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is tuple:
        count = "" if args[-1] is Ellipsis else f"{len(args)} "
        noun = "tables" if dataclasses.is_dataclass(args[0]) else _NOUNS[args[0]][1]
        each = _limits(rule.get("each", {}))
        return f"an array of {count}{noun}" + (f", each {each}" if each else "")
    if origin in (types.UnionType, typing.Union):  # None is the unset default (TOML has no null)
        return _describe(args[0], rule)
    if dataclasses.is_dataclass(hint):
        return "a table"
    limits = _limits(rule)
    return limits if "one_of" in rule else f"{_NOUNS[hint][0]} {limits}".strip()


def _limits(rule: dict) -> str:
    if "one_of" in rule:
        return "one of " + ", ".join(_toml_value(v) for v in rule["one_of"])
    return rule.get("text", "")


def _in_range(v, rule: dict) -> bool:
    return (("one_of" not in rule or v in rule["one_of"])
            and ("gt" not in rule or v > rule["gt"]) and ("ge" not in rule or v >= rule["ge"])
            and ("lt" not in rule or v < rule["lt"]) and ("le" not in rule or v <= rule["le"]))


def _scalar(v, hint):
    """v as `hint` (bool, int, float or str; an integer is a number too), or None if it is not one."""
    if hint is bool:
        return v if isinstance(v, bool) else None
    if isinstance(v, bool):
        return None
    if hint is int:
        return v if isinstance(v, int) else None
    if hint is float:
        try:
            f = float(v) if isinstance(v, (int, float)) else math.nan
        except OverflowError:  # an integer beyond float range
            return None
        return f if math.isfinite(f) else None
    return v if isinstance(v, str) else None


def _value(v, hint, rule: dict, path: tuple):
    """The checked value of the field at `path` (arrays as tuples, integers as floats where a
    number is wanted); ConfigError if its type or range is wrong."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (types.UnionType, typing.Union):
        return None if v is None else _value(v, args[0], rule, path)
    if dataclasses.is_dataclass(hint):
        return v if isinstance(v, hint) else _build(hint, v, path)
    if origin is tuple:
        if not isinstance(v, (list, tuple)) or (args[-1] is not Ellipsis and len(v) != len(args)):
            raise _invalid(path, v, _describe(hint, rule))
        if dataclasses.is_dataclass(args[0]):
            return tuple(_value(x, args[0], {}, path + (i,)) for i, x in enumerate(v))
        try:
            return tuple(_value(x, args[0], rule.get("each", {}), path + (i,)) for i, x in enumerate(v))
        except ConfigError:
            raise _invalid(path, v, _describe(hint, rule)) from None
    out = _scalar(v, hint)
    if out is None or not _in_range(out, rule):
        raise _invalid(path, v, _describe(hint, rule))
    return out


def _build(cls, d, path: tuple):
    """Instantiate dataclass `cls` from the table `d` at `path`, every key checked."""
    if not isinstance(d, dict):
        raise _invalid(path, d, "a table")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        where = ("in " + (f"[{path[0]}]" if len(path) == 1 else _where(path))) if path else "at the top level"
        raise _error(path + (unknown[0],), f"unknown key(s) {unknown} {where}; known: {sorted(fields)}")
    missing = [k for k, f in fields.items() if k not in d and f.default is dataclasses.MISSING
               and f.default_factory is dataclasses.MISSING]
    if missing:
        raise _error(path, f"{_where(path)}: missing key(s) {missing}")
    hints = typing.get_type_hints(cls)
    return cls(**{k: _value(v, hints[k], dict(fields[k].metadata), path + (k,)) for k, v in d.items()})


def validate(cfg: RunConfig) -> None:
    """Raise ConfigError on a value of the wrong type or out of its range (a config built in
    code, e.g. by dataclasses.replace, was not checked) or on keys that disagree."""
    _agree(_build(RunConfig, to_dict(cfg), ()))


def _agree(cfg: RunConfig) -> None:
    """The rules that tie keys together."""
    d, m, t = cfg.data, cfg.model, cfg.train
    if d.source == "files" and not d.paths:
        raise _invalid(("data", "paths"), [], "the trial files or folders (data.source = \"files\")")
    if abs(sum(d.split) - 1) > 1e-6:
        raise _invalid(("data", "split"), list(d.split), "three fractions summing to 1")
    if m.d_model % m.n_heads:
        raise _invalid(("model", "n_heads"), m.n_heads, f"a divisor of model.d_model ({m.d_model})")
    if m.clock == "cadence" and "cadence" not in m.condition:
        raise _invalid(("model", "clock"), m.clock, "\"none\" unless \"cadence\" is in model.condition")
    for name in ("condition_mean", "condition_scale"):
        if len(getattr(m, name)) != len(m.condition):
            raise _invalid(("model", name), list(getattr(m, name)),
                           f"one value per name of model.condition {list(m.condition)}")
    if not t.stages:
        raise _invalid(("train", "stages"), [], "at least one [[train.stages]]")
    if t.spike_factor and not t.spike_factor > 1.0:
        raise _invalid(("train", "spike_factor"), t.spike_factor, "0 (off) or a number > 1")


def from_dict(d: dict) -> RunConfig:
    """RunConfig from a nested dict (a TOML document or a checkpoint's stored config)."""
    cfg = _build(RunConfig, d, ())
    _agree(cfg)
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


# ------------------------------------------------------------------- files and inheritance

def merge(base: dict, over: dict) -> dict:
    """Tables of `over` merged into those of `base` key by key (over wins; arrays replaced)."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _leaves(d: dict, origin: Path, prefix: tuple = ()) -> dict:
    """{key path: origin} for every key of `d`, in nested tables too (arrays are values)."""
    out = {}
    for k, v in d.items():
        out[prefix + (k,)] = origin
        if isinstance(v, dict):
            out.update(_leaves(v, origin, prefix + (k,)))
    return out


@dataclass(frozen=True)
class Document:
    """A config file with its bases merged in: `tables` (the merged TOML) and `origins` (for
    each key path, the file that set it)."""

    path: Path
    tables: dict
    origins: dict

    def config(self, overrides: dict | None = None, ignore: tuple = ()) -> RunConfig:
        """The RunConfig of these tables, without the top-level tables in `ignore` (e.g. a
        study's own), with `overrides` (set by this document's file) merged over them; an
        error names the file that set the key."""
        d = merge({k: v for k, v in self.tables.items() if k not in ignore}, overrides or {})
        origins = {**self.origins, **_leaves(overrides or {}, self.path)}
        try:
            return from_dict(d)
        except ConfigError as e:
            raise ConfigError(f"{_origin(origins, getattr(e, 'key', ()), self.path)}: {e}") from None


def _origin(origins: dict, key: tuple, default: Path) -> Path:
    """The file that set `key` (or the innermost table holding it), else `default`."""
    for n in range(len(key), 0, -1):
        if key[:n] in origins:
            return origins[key[:n]]
    return default


def _base_path(base, including: Path) -> Path:
    """Where `base = "..."` in file `including` points: next to it, else a shipped config."""
    if not isinstance(base, str) or not base:
        raise ConfigError(f"{including}: base = {_show(base)}: expected a config file name")
    near = including.parent / base
    if near.is_file():
        return near
    try:
        return resources.path(f"configs/{base}")
    except FileNotFoundError:
        raise ConfigError(f"{including}: base = {_show(base)}: no file {near} and no shipped "
                          f"config of that name (gaitdrake/resources/configs/)") from None


def _parse(path: Path) -> dict:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such config file")
    try:
        return tomllib.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not UTF-8 text (byte {e.start})") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: invalid TOML ({e})") from None


def read(path: str | Path, _chain: tuple = ()) -> Document:
    """The config file `path` with its `base` chain merged in (module docstring)."""
    path = Path(path)
    chain = _chain + (path.resolve(),)
    if path.resolve() in _chain:
        raise ConfigError("config base cycle: " + " -> ".join(str(p) for p in chain))
    d = _parse(path)
    base = d.pop("base", None)
    own = _leaves(d, path)
    if base is None:
        return Document(path, d, own)
    parent = read(_base_path(base, path), chain)
    return Document(path, merge(parent.tables, d), {**parent.origins, **own})


def load(path: str | Path) -> RunConfig:
    """The run configuration in TOML file `path` (bases merged, every key checked)."""
    return read(path).config()


# ------------------------------------------------------------------------------ writing

def dumps(cfg: RunConfig) -> str:
    """TOML text of `cfg` (written into each run folder as config.toml; no `base`)."""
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

"""The run configs shipped in studies/configs/ load and validate (unknown keys are errors)."""
from pathlib import Path

import pytest

from gaitdrake import config as C

CONFIGS = Path(__file__).resolve().parent.parent / "studies" / "configs"


@pytest.mark.parametrize("name", ["demo.toml", "long.toml", "long_10ms.toml"])
def test_shipped_run_configs_load(name):
    cfg = C.load(CONFIGS / name)
    C.validate(cfg)
    assert cfg.model.kind == "physics" and cfg.train.lr_schedule == "cosine"


def _planned(c):
    return sum(s.epochs for s in c.train.stages) * c.train.batches_per_epoch


def test_long_run_differs_from_the_demo_only_in_batch_length_and_budget():
    demo, long = C.load(CONFIGS / "demo.toml"), C.load(CONFIGS / "long_10ms.toml")
    assert demo.model == long.model and demo.loss == long.loss and demo.data == long.data
    assert demo.train.lr == long.train.lr and demo.train.eval_length == long.train.eval_length
    assert [s.length for s in demo.train.stages] == [s.length for s in long.train.stages]
    assert _planned(demo) == 600 and _planned(long) == 1600
    assert (demo.train.batch_size, long.train.batch_size) == (4, 8)


def test_the_5ms_long_run_covers_the_same_seconds_as_the_demo():
    """long.toml (the earlier demo's 5 ms step) trains and evaluates on windows of the same
    duration as the 10 ms demo, so their test RMSEs compare."""
    demo, long = C.load(CONFIGS / "demo.toml"), C.load(CONFIGS / "long.toml")
    assert demo.model.dt == 2 * long.model.dt == 0.01
    seconds = lambda c, n: n * c.model.dt  # noqa: E731
    assert seconds(demo, demo.train.eval_length) == pytest.approx(0.5)
    assert seconds(long, long.train.eval_length) == pytest.approx(0.5)
    assert demo.loss == long.loss and demo.train.lr == long.train.lr


def test_finetune_config_matches_the_model_it_starts_from():
    """train.init_from needs the same [model]: the shipped fine-tune config must stay in step
    with the run it fine-tunes."""
    ft, long = C.load(CONFIGS / "finetune200.toml"), C.load(CONFIGS / "long.toml")
    assert ft.train.init_from == "runs/long" and ft.model == long.model
    assert ft.train.eval_length == max(s.length for s in ft.train.stages) == 200


@pytest.mark.parametrize("name", ["style_transfer.toml", "style_transfer_long.toml",
                                  "style_transfer_long_10ms.toml"])
def test_style_transfer_configs_validate(name):
    import tomllib

    d = tomllib.loads((CONFIGS / name).read_text())
    d.pop("study")
    cfg = C.from_dict(d)
    assert "cadence" in cfg.model.condition


def test_the_10ms_style_config_is_the_5ms_one_over_the_same_seconds():
    import tomllib

    a, b = (tomllib.loads((CONFIGS / n).read_text())
            for n in ("style_transfer_long.toml", "style_transfer_long_10ms.toml"))
    ca, cb = (C.from_dict({k: v for k, v in d.items() if k != "study"}) for d in (a, b))
    assert cb.model.dt == 2 * ca.model.dt
    assert [2 * s.length for s in cb.train.stages] == [s.length for s in ca.train.stages]
    assert [s.epochs for s in cb.train.stages] == [s.epochs for s in ca.train.stages]
    assert 2 * cb.train.eval_length == ca.train.eval_length
    assert 2 * b["study"]["frames"] == a["study"]["frames"]
    assert cb.loss == ca.loss and cb.train.lr == ca.train.lr

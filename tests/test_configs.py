"""The run configs shipped in studies/configs/ load and validate (unknown keys are errors)."""
from pathlib import Path

import pytest

from gaitdrake.vae import config as C

CONFIGS = Path(__file__).resolve().parent.parent / "studies" / "configs"


@pytest.mark.parametrize("name", ["demo.toml", "long.toml", "long_10ms.toml"])
def test_shipped_run_configs_load(name):
    cfg = C.load(CONFIGS / name)
    C.validate(cfg)
    assert cfg.model.kind == "physics" and cfg.train.lr_schedule == "cosine"


def _planned(c):
    return sum(s.epochs for s in c.train.stages) * c.train.batches_per_epoch


def _seconds(c, frames):
    return frames * c.model.dt


def test_the_demo_and_the_long_runs_train_and_score_the_same_seconds_of_gait():
    """The demo (20 ms step), long_10ms.toml (10 ms) and long.toml (5 ms) train on windows of
    0.1 s growing to 0.5 s and score 0.5 s windows, with the same loss and learning rate, so
    their test RMSEs compare; they differ in step, batch and iterations."""
    demo = C.load(CONFIGS / "demo.toml")
    runs = [demo, C.load(CONFIGS / "long_10ms.toml"), C.load(CONFIGS / "long.toml")]
    assert [c.model.dt for c in runs] == [0.02, 0.01, 0.005]
    for c in runs:
        assert _seconds(c, c.train.eval_length) == pytest.approx(0.5)
        assert _seconds(c, c.train.stages[0].length) == pytest.approx(0.1)
        assert _seconds(c, c.train.stages[-1].length) == pytest.approx(0.5)
        assert c.loss == demo.loss and c.train.lr == demo.train.lr
        assert c.train.lr_final == demo.train.lr_final
    assert [(c.train.batch_size, _planned(c)) for c in runs] == [(6, 1500), (8, 1600), (8, 1600)]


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

"""studies/style_transfer.py's cadence measurement on contact-force patterns with known steps."""
import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "studies"))
from reconstruction import variants  # noqa: E402
from style_transfer import cadence_of, foot_strikes  # noqa: E402

from gaitdrake import resources  # noqa: E402
from gaitdrake.errors import ConfigError  # noqa: E402
from gaitdrake.vae import config as C  # noqa: E402

DT, W = 0.005, 735.0


def walking_forces(cadence: float, seconds: float, stance: float = 0.62, first: float = 0.05):
    """[T, 8, 3] normal forces (N) of alternating feet: a step every 60/cadence s, each foot
    loaded for `stance` of its stride (2 steps), the right foot starting half a stride later."""
    T = int(round(seconds / DT))
    f = np.zeros((T, 8, 3))
    stride = 120.0 / cadence
    t = np.arange(T) * DT
    for side, offset in ((slice(0, 4), first), (slice(4, 8), first + stride / 2)):
        phase = ((t - offset) % stride) / stride
        loaded = (phase < stance) & (t >= offset)
        f[loaded, side, 2] = 0.3 * W  # 4 spheres x 0.3 BW
    return f


def test_cadence_of_regular_walking_is_recovered():
    for cadence in (90.0, 110.0, 130.0):
        strikes = foot_strikes(walking_forces(cadence, 3.0), DT, W)
        assert len(strikes) >= 3
        assert math.isclose(cadence_of(strikes), cadence, rel_tol=0.02)


def test_touchdown_chatter_is_one_strike_and_short_lifts_are_none():
    f = walking_forces(110.0, 2.0)
    on = np.flatnonzero(f[:, 0, 2] > 0)
    second = on[np.flatnonzero(np.diff(on) > 1)[0] + 1]  # the left foot's first real strike
    f[second + 3:second + 6, :4] = 0.0  # a 15 ms bounce just after that touchdown
    assert second * DT in foot_strikes(f, DT, W)
    assert foot_strikes(f, DT, W) == foot_strikes(walking_forces(110.0, 2.0), DT, W)
    tap = np.zeros((200, 8, 3))
    tap[:, 4:, 2] = 0.3 * W                     # right foot always loaded
    tap[:40, :4, 2] = tap[50:, :4, 2] = 0.3 * W  # left lifted for 50 ms only: no step
    assert foot_strikes(tap, DT, W) == []
    assert math.isnan(cadence_of([0.4]))


def test_the_reconstruction_study_trains_each_variant_by_the_demo_recipe():
    """studies/configs/reconstruction.toml: the demo's config with only the model kind and
    controller varied, so its MLP row is the demo's run."""
    configs = Path(__file__).resolve().parent.parent / "studies" / "configs"
    demo = C.load(resources.path("configs/demo.toml"))
    got = variants(configs / "reconstruction.toml")
    assert [(c.model.kind, c.model.controller) for _, c in got] == [
        ("physics", "pd"), ("physics", "mlp"), ("kinematic", "mlp")]
    for _, c in got:
        C.validate(c)
        assert c.data == demo.data and c.loss == demo.loss and c.seed == demo.seed
        assert c.model.dt == demo.model.dt and c.train.stages == demo.train.stages
    mlp = got[1][1]
    assert mlp.model == demo.model
    assert mlp.train == type(demo.train)(**{**demo.train.__dict__, "record_every": 0})
    assert got[0][1].model.kp == 125.0
    for _, c in variants(configs / "reconstruction_5ms.toml"):
        C.validate(c)


def test_a_study_variant_with_a_bad_value_names_the_study_file(tmp_path):
    p = tmp_path / "study.toml"
    p.write_text('base = "nope.toml"\n\n[[study.variants]]\nname = "a"\n')
    with pytest.raises(ConfigError, match="nope.toml"):
        variants(p)
    p.write_text('base = "demo.toml"\n\n[[study.variants]]\nname = "a"\nmodel = { kind = "physic" }\n')
    with pytest.raises(ConfigError, match=r"study\.toml: \[model\] kind = \"physic\": expected one of"):
        variants(p)
    p.write_text('base = "demo.toml"\n')
    with pytest.raises(ConfigError, match="no \\[\\[study.variants\\]\\]"):
        variants(p)

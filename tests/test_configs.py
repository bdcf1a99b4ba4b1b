"""gaitdrake.vae.config: the shipped run configs load, `base` inheritance, every key type- and
range-checked with one line naming the file, table and key, and no torch import."""
import dataclasses
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from gaitdrake import resources
from gaitdrake.vae import config as C

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "studies" / "configs"
DEMO = resources.path("configs/demo.toml")


def test_importing_the_config_module_does_not_import_torch():
    code = ("import sys, gaitdrake.vae.config as c; c.load(sys.argv[1]); "
            "print([m for m in sys.modules if m == 'torch' or m.startswith('torch.')])")
    out = subprocess.run([sys.executable, "-c", code, str(DEMO)], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize("name", ["long.toml", "long_10ms.toml", "finetune200.toml"])
def test_shipped_run_configs_load(name):
    cfg = C.load(CONFIGS / name)
    C.validate(cfg)
    assert cfg.model.kind == "physics" and cfg.train.lr_schedule == "cosine"


def test_every_study_config_states_only_what_differs_from_its_base():
    """Each file has a base, and no key it states repeats the value it inherits."""
    for path in sorted(CONFIGS.glob("*.toml")):
        own = tomllib.loads(path.read_text())
        assert "base" in own, path.name
        inherited = C.read(_base_of(path, own["base"])).tables
        for table, body in own.items():
            if isinstance(body, dict) and table in inherited:
                same = [k for k, v in body.items() if inherited[table].get(k) == v]
                assert not same, (path.name, table, same)


def _base_of(path: Path, base: str) -> Path:
    near = path.parent / base
    return near if near.is_file() else resources.path(f"configs/{base}")


def _planned(c):
    return sum(s.epochs for s in c.train.stages) * c.train.batches_per_epoch


def _seconds(c, frames):
    return frames * c.model.dt


def test_the_demo_and_the_long_runs_train_and_score_the_same_seconds_of_gait():
    """The demo (20 ms step), long_10ms.toml (10 ms) and long.toml (5 ms) train on windows of
    0.1 s growing to 0.5 s and score 0.5 s windows, with the same loss and learning rate, so
    their test RMSEs compare; they differ in step, batch and iterations."""
    demo = C.load(DEMO)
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
    cfg = C.read(CONFIGS / name).config(ignore=("study",))
    assert "cadence" in cfg.model.condition


def test_the_10ms_style_config_is_the_5ms_one_over_the_same_seconds():
    a, b = (C.read(CONFIGS / n) for n in ("style_transfer_long.toml", "style_transfer_long_10ms.toml"))
    ca, cb = (d.config(ignore=("study",)) for d in (a, b))
    assert cb.model.dt == 2 * ca.model.dt
    assert [2 * s.length for s in cb.train.stages] == [s.length for s in ca.train.stages]
    assert [s.epochs for s in cb.train.stages] == [s.epochs for s in ca.train.stages]
    assert 2 * cb.train.eval_length == ca.train.eval_length
    assert 2 * b.tables["study"]["frames"] == a.tables["study"]["frames"]
    assert b.tables["study"]["cadences"] == a.tables["study"]["cadences"]  # inherited
    assert cb.loss == ca.loss and cb.train.lr == ca.train.lr


# ------------------------------------------------------------------------------ inheritance

def _write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def test_base_next_to_the_file_merges_tables_key_by_key(tmp_path):
    _write(tmp_path / "a.toml", 'seed = 4\n[model]\nkind = "kinematic"\nz_dim = 5\n'
                                '[train]\nlr = 2e-3\n[[train.stages]]\nlength = 9\nepochs = 2\n')
    b = _write(tmp_path / "b.toml", 'base = "a.toml"\n[model]\nz_dim = 6\n[train]\nbatch_size = 3\n'
                                    '[[train.stages]]\nlength = 7\nepochs = 1\n')
    cfg = C.load(b)
    assert (cfg.seed, cfg.model.kind, cfg.model.z_dim) == (4, "kinematic", 6)
    assert (cfg.train.lr, cfg.train.batch_size) == (2e-3, 3)
    assert cfg.train.stages == (C.Stage(7, 1),)  # arrays are replaced, not merged


def test_a_base_not_next_to_the_file_is_a_shipped_config(tmp_path):
    mine = _write(tmp_path / "x" / "mine.toml", 'base = "demo.toml"\n[train]\nbatch_size = 2\n')
    cfg, demo = C.load(mine), C.load(DEMO)
    assert cfg.train.batch_size == 2
    assert cfg == C.from_dict(C.merge(C.to_dict(demo), {"train": {"batch_size": 2}}))
    # a file next to it of the same name wins over the shipped one
    _write(tmp_path / "x" / "demo.toml", "seed = 9\n")
    assert C.load(mine).seed == 9 and C.load(mine).model.dt == C.ModelConfig().dt


def test_a_chain_of_bases_and_a_cycle(tmp_path):
    _write(tmp_path / "a.toml", 'base = "demo.toml"\nseed = 1\n')
    _write(tmp_path / "b.toml", 'base = "a.toml"\n[loss]\nw_vgrf = 0.5\n')
    cfg = C.load(tmp_path / "b.toml")
    assert (cfg.seed, cfg.loss.w_vgrf, cfg.model.dt) == (1, 0.5, 0.02)
    _write(tmp_path / "c.toml", 'base = "d.toml"\n')
    _write(tmp_path / "d.toml", 'base = "c.toml"\n')
    with pytest.raises(C.ConfigError, match=r"cycle: .*c\.toml -> .*d\.toml -> .*c\.toml"):
        C.load(tmp_path / "c.toml")
    _write(tmp_path / "e.toml", 'base = "e.toml"\n')
    with pytest.raises(C.ConfigError, match="cycle"):
        C.load(tmp_path / "e.toml")
    _write(tmp_path / "f.toml", 'base = "nowhere.toml"\n')
    with pytest.raises(C.ConfigError, match=r"f\.toml: base = \"nowhere\.toml\": no file"):
        C.load(tmp_path / "f.toml")


# ------------------------------------------------------------------------------- checking

@pytest.mark.parametrize("table,line,message", [
    ("train", 'lr = "fast"', '[train] lr = "fast": expected a number > 0'),
    ("train", "lr = 0.0", "[train] lr = 0.0: expected a number > 0"),
    ("train", "lr = nan", "[train] lr = nan: expected a number > 0"),
    ("train", "batch_size = 2.5", "[train] batch_size = 2.5: expected an integer >= 1"),
    ("train", "workers = -1", "[train] workers = -1: expected an integer >= 0"),
    ("train", 'lr_schedule = "step"', '[train] lr_schedule = "step": expected one of "constant", "cosine"'),
    ("train", "lr_final = 1.5", "[train] lr_final = 1.5: expected a number in [0, 1]"),
    ("train", "spike_factor = 0.5", "[train] spike_factor = 0.5: expected 0 (off) or a number > 1"),
    ("train", "rewind_lr_factor = 0", "[train] rewind_lr_factor = 0: expected a number in (0, 1]"),
    ("train", "stages = []", "[train] stages = []: expected at least one [[train.stages]]"),
    ("train", "stages = [{length = 2, epochs = 1}]", "[train] stages[0].length = 2: expected an integer >= 3"),
    ("train", "stages = [{epochs = 1}]", "[train] stages[0]: missing key(s) ['length']"),
    ("loss", "learn_sigma = 1", "[loss] learn_sigma = 1: expected true or false"),
    ("loss", "w_vgrf = -1.0", "[loss] w_vgrf = -1.0: expected a number >= 0"),
    ("data", "split = [0.5, 0.5]", "[data] split = [0.5, 0.5]: expected an array of 3 numbers, each in [0, 1]"),
    ("data", "split = [0.5, 0.25, 0.5]", "[data] split = [0.5, 0.25, 0.5]: expected three fractions summing to 1"),
    ("data", "paths = [1]", "[data] paths = [1]: expected an array of strings"),
    ("model", 'kind = "physical"', '[model] kind = "physical": expected one of "physics", "kinematic"'),
    ("model", "n_heads = 3", "[model] n_heads = 3: expected a divisor of model.d_model (64)"),
    ("model", 'clock = "latent"', '[model] clock = "latent": expected one of "none", "cadence"'),
    ("model", 'clock = "cadence"', '[model] clock = "cadence": expected "none" unless "cadence" is in model.condition'),
    ("model", 'condition = ["cadence"]', "[model] condition_mean = []: expected one value per name of model.condition ['cadence']"),
])
def test_a_bad_value_is_one_line_naming_file_table_key_and_expectation(tmp_path, table, line, message):
    path = _write(tmp_path / "run.toml", f'base = "demo.toml"\n[{table}]\n{line}\n')
    with pytest.raises(C.ConfigError) as e:
        C.load(path)
    assert str(e.value) == f"{path}: {message}"


def test_the_error_names_the_file_that_set_the_key(tmp_path):
    _write(tmp_path / "a.toml", 'base = "demo.toml"\n[train]\nbatch_size = 0\n')
    b = _write(tmp_path / "b.toml", 'base = "a.toml"\n[train]\nlr = 1e-3\n')
    with pytest.raises(C.ConfigError, match=r"a\.toml: \[train\] batch_size = 0"):
        C.load(b)
    _write(tmp_path / "c.toml", 'base = "demo.toml"\n[train]\nlrr = 1e-3\n')
    with pytest.raises(C.ConfigError, match=r"c\.toml: unknown key\(s\) \['lrr'\] in \[train\]"):
        C.load(tmp_path / "c.toml")
    with pytest.raises(C.ConfigError, match=r"unknown key\(s\) \['warm_start'\] at the top level"):
        C.from_dict({"warm_start": {"windows": 4}})


def test_seed_and_top_level_tables_are_checked(tmp_path):
    for text, message in (("seed = -1", "seed = -1: expected an integer >= 0"),
                          ("seed = true", "seed = true: expected an integer >= 0"),
                          ("train = 5", "train = 5: expected a table"),
                          ("base = 3", "base = 3: expected a config file name")):
        path = _write(tmp_path / "t.toml", text + "\n")
        with pytest.raises(C.ConfigError) as e:
            C.load(path)
        assert str(e.value) == f"{path}: {message}"


def test_damaged_files_are_one_line_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b'seed = 0\n[train]\nlr = "\xff\xfe"\n')
    with pytest.raises(C.ConfigError, match="bad.toml: not UTF-8 text"):
        C.load(bad)
    bad.write_text("[train\nlr = 1\n")
    with pytest.raises(C.ConfigError, match="bad.toml: invalid TOML"):
        C.load(bad)
    with pytest.raises(FileNotFoundError, match="no such config file"):
        C.load(tmp_path / "none.toml")


def test_validate_checks_a_config_built_in_code():
    cfg = C.load(DEMO)
    with pytest.raises(C.ConfigError, match=r"\[train\] lr = \"fast\": expected a number > 0"):
        C.validate(dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, lr="fast")))
    C.validate(cfg)


def test_dumps_round_trips_and_integers_are_numbers_where_numbers_are_expected(tmp_path):
    cfg = C.load(DEMO)
    assert cfg.train.budget_seconds == 900.0 and isinstance(cfg.train.budget_seconds, float)
    path = _write(tmp_path / "config.toml", C.dumps(cfg))
    assert C.load(path) == cfg


@pytest.mark.parametrize("args", [["train"], ["demo"]])
def test_the_cli_reports_a_bad_value_in_one_line_with_exit_2(tmp_path, args):
    path = _write(tmp_path / "fast.toml", 'base = "demo.toml"\n[train]\nlr = "fast"\n')
    cmd = ([sys.executable, "-m", "gaitdrake.cli.main", "train", "--config", str(path), "--out",
            str(tmp_path / "run")] if args == ["train"] else
           [sys.executable, "-m", "gaitdrake.cli.demo", "--config", str(path), "--out", str(tmp_path / "run")])
    out = subprocess.run(cmd, capture_output=True, text=True)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in out.stderr
    assert lines[0].endswith(f'{path}: [train] lr = "fast": expected a number > 0')
    assert not (tmp_path / "run").exists()

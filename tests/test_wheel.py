"""The wheel carries what a user needs: built from the source and installed outside the source
tree (no editable link), it runs the CLI and loads the skeleton from its own package data.

Offline and without touching the working tree: the build reads a copy of the sources, uses the
environment's setuptools (no build isolation) and pip never consults an index.
"""
import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

from gaitdrake.body.skeleton import Subject, info

ROOT = Path(__file__).resolve().parent.parent
PIP = [sys.executable, "-m", "pip", "--disable-pip-version-check", "--no-input"]


def _run(cmd, **kw):
    done = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, **kw)
    assert done.returncode == 0, f"{cmd}: exit {done.returncode}\n{done.stdout}\n{done.stderr}"
    return done.stdout


def _build(tmp_path) -> Path:
    src = tmp_path / "src"
    shutil.copytree(ROOT / "gaitdrake", src / "gaitdrake",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    _run(PIP + ["wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q",
                "-w", tmp_path / "dist", src], cwd=tmp_path)
    wheels = sorted((tmp_path / "dist").glob("gaitdrake-*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


def test_wheel_ships_the_resources_and_runs_outside_the_tree(tmp_path):
    wheel = _build(tmp_path)
    names = set(zipfile.ZipFile(wheel).namelist())
    resources = ROOT / "gaitdrake" / "resources"
    data = {p.relative_to(ROOT).as_posix() for p in resources.rglob("*")
            if p.is_file() and p.suffix not in (".py", ".pyc")}
    assert data and data <= names, f"package data missing from the wheel: {sorted(data - names)}"
    assert not any(n.startswith(("tests/", "models/", "studies/")) for n in names)

    site = tmp_path / "site"
    _run(PIP + ["install", "--no-deps", "--no-index", "-q", "--target", site, wheel])
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site)}
    probe = ("import json, gaitdrake, gaitdrake.resources as r; "
             "from gaitdrake.body.skeleton import load; sk = load(); "
             "print(json.dumps([gaitdrake.__file__, str(r.path('skeleton.sdf')), "
             "str(r.path('configs/demo.toml')), sk.plant.num_positions()]))")
    package, sdf, config, nq = json.loads(_run([sys.executable, "-c", probe], cwd=elsewhere, env=env))
    for p in (package, sdf, config):
        assert Path(p).resolve().is_relative_to(site.resolve()), p
    assert nq == 21
    assert Path(sdf).read_bytes() == (ROOT / "models" / "skeleton.sdf").read_bytes()

    out = _run([sys.executable, "-m", "gaitdrake.cli.main", "model", "info", "--json"],
               cwd=elsewhere, env=env)
    assert json.loads(out) == json.loads(json.dumps(info(Subject(1.75, 75.0))))

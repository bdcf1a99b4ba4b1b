"""Files shipped inside the package (the wheel carries them): the skeleton SDF, normative gait
curves, marker protocols, the demo's configuration.

`models/skeleton.sdf` at the repository root is the generated original (models/build_skeleton.py
writes both copies; a test checks they are identical).
"""
from __future__ import annotations

from importlib import resources
from pathlib import Path


def path(name: str) -> Path:
    """Filesystem path of the shipped resource `name` (e.g. "skeleton.sdf", "configs/demo.toml")."""
    p = resources.files(__name__).joinpath(name)
    if not p.is_file():
        raise FileNotFoundError(f"gaitdrake resource {name!r} is not in the installed package")
    return Path(str(p))

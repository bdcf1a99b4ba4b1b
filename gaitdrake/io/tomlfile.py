"""Reading a user's TOML file (marker mappings, subject files) with one-line errors."""
from __future__ import annotations

import tomllib
from pathlib import Path

from gaitdrake.errors import DataError


def read_toml(path: str | Path, what: str) -> dict:
    """The tables of the TOML file `path`; DataError naming the file and `what` it should be
    (e.g. "mapping file") when it is missing, not UTF-8 or not valid TOML."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such {what}")
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise DataError(f"{path}: not a valid TOML {what} ({e})") from None

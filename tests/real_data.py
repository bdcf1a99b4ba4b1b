"""Where the tests find the real laboratory recordings: $GAITDRAKE_REAL_DATA, else
`<repo>/../shared/data/real` (the copy laid beside every clone, CI's included; its README gives
each file's source and licence). Tests that need them skip, saying why, when they are absent."""
import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
REAL = Path(os.environ.get("GAITDRAKE_REAL_DATA", REPO.parent / "shared" / "data" / "real"))


def needs(*names: str):
    """pytest mark: skip unless REAL holds every file in `names` (or the folder, if none named)."""
    present = REAL.is_dir() and all((REAL / n).exists() for n in names)
    return pytest.mark.skipif(not present, reason=f"real recordings {names or ''} not found in "
                              f"{REAL} (set GAITDRAKE_REAL_DATA to a copy of shared/data/real)")

"""What several benchmarks share (they run as ``python bench/NAME.py``, so this directory
is on their path)."""

from __future__ import annotations

import shutil
from pathlib import Path


def copy_run(root: Path, ws: Path, names) -> None:
    """Copy a finished run's ``names`` (files and folders under ``root``, links kept as
    links) into ``ws``; names that are not there are left out."""
    for name in names:
        src = root / name
        if src.is_dir():
            shutil.copytree(src, ws / name, symlinks=True)
        elif src.exists():
            shutil.copy2(src, ws / name)

"""Temporary files for atomic writes (fill beside the target, then ``os.replace``)."""

from __future__ import annotations

import secrets
from pathlib import Path


def temp_path_beside(path: Path, suffix: str = ".tmp") -> Path:
    """A new, empty, hidden file in ``path``'s folder. It is created like a plain
    ``open(path, "w")``, so it gets the umask's permissions (mkstemp's 0600 would survive the
    rename)."""
    while True:
        temp = path.parent / f".{path.stem}.{secrets.token_hex(6)}{suffix}"
        try:
            with open(temp, "x"):
                return temp
        except FileExistsError:
            continue

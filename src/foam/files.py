"""Temporary files for atomic writes (fill beside the target, then ``os.replace``)."""

from __future__ import annotations

import os
import re
import secrets
from pathlib import Path

TEMP_SUFFIX = ".tmp"


def temp_path_beside(path: Path, suffix: str = TEMP_SUFFIX) -> Path:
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


def process_temp_path(path: Path) -> Path:
    """Where this process writes ``path`` before renaming it into place: ``.<name>.<pid>.tmp``
    beside it. The pid keeps concurrent writers apart and tells a cleanup whose temp it is."""
    return path.with_name(f".{path.name}.{os.getpid()}{TEMP_SUFFIX}")


def temp_owner(temp: Path) -> int | None:
    """The pid in a ``process_temp_path`` name; None for any other name."""
    match = re.fullmatch(rf"\..+\.(\d+){re.escape(TEMP_SUFFIX)}", temp.name)
    return int(match[1]) if match else None

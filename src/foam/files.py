"""Temporary files for atomic writes (fill beside the target, then ``os.replace``)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def temp_path_beside(path: Path, suffix: str = ".tmp") -> Path:
    """An empty, hidden temporary file in ``path``'s folder, with the permissions a plain
    ``open(path, "w")`` would give (mkstemp's are 0600, which a rename would carry over)."""
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=suffix)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(name, 0o666 & ~umask)
    return Path(name)

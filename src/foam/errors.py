"""One error family for the files foam reads: a damaged, truncated or wrong file is one line
naming the file, what is wrong with it and what to do.

Every reader wraps its parse of one file in :func:`reading`, which turns whatever the parser
raised (h5py's OSError, safetensors' SafetensorError, a JSONDecodeError, a KeyError for a
missing field) into an :class:`InputFileError`; ``foam.cli.main`` prints it as one line and
exits 2. Kept free of heavy imports: ``import foam`` must stay light.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

__all__ = ["CHECKPOINT_FIX", "RESUME_FIX", "InputFileError", "first_line", "reading"]

CHECKPOINT_FIX = "re-copy the checkpoint folder, or pick another checkpoint"
RESUME_FIX = ("re-copy the checkpoint, or point checkpoints/last at an earlier step folder "
              "(ln -sfn STEP checkpoints/last) and resume from there")


class InputFileError(ValueError):
    """A file foam reads is damaged, truncated or not what it should be.

    ``str()`` is ``"<path>: <problem>; <fix>"``. The three parts are the exception's args, so
    it pickles across evaluation worker processes unchanged.
    """

    def __init__(self, path: str | Path, problem: str, fix: str):
        super().__init__(str(path), problem, fix)

    @property
    def path(self) -> Path:
        return Path(self.args[0])

    @property
    def problem(self) -> str:
        return self.args[1]

    @property
    def fix(self) -> str:
        return self.args[2]

    def __str__(self) -> str:
        return f"{self.args[0]}: {self.args[1]}; {self.args[2]}"


def first_line(error: BaseException) -> str:
    """The first line of ``error``'s message (h5py and safetensors add detail lines)."""
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__


@contextlib.contextmanager
def reading(path: str | Path, fix: str, error: type[InputFileError] = InputFileError) -> Iterator[None]:
    """Raise ``error(path, "cannot be read (<reason>)", fix)`` for any failure inside the block
    (``"is missing"`` when the file is not there).

    Keep the block to reading and parsing ``path``: any exception there means the file is not
    what it should be (each parser has its own exception types, and a damaged file can trip
    any of them). Errors of the family pass through unchanged.
    """
    try:
        yield
    except InputFileError:
        raise
    except FileNotFoundError as cause:
        raise error(path, "is missing", fix) from cause
    except Exception as cause:
        raise error(path, f"cannot be read ({type(cause).__name__}: {first_line(cause)})", fix) from cause

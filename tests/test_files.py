"""Temp names beside a file: the writer's pid can be read back, other names are not taken for one."""

from __future__ import annotations

import os
from pathlib import Path

from foam.files import process_temp_path, temp_owner


def test_a_process_temp_names_its_writer_and_other_names_name_none(tmp_path):
    temp = process_temp_path(tmp_path / "frames-96x144.npy")
    assert temp.parent == tmp_path and temp.name.startswith(".frames-96x144.npy.")
    assert temp_owner(temp) == os.getpid()
    for other in (".12.tmp", "frames.12.tmp", ".frames.npy.tmp", ".frames.npy.12.part", ".frames.npy.x12.tmp"):
        assert temp_owner(Path(other)) is None, other

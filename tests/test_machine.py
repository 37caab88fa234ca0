"""foam.machine: CPUs of one name told apart, and only the differing fields named."""

from __future__ import annotations

import pytest
import torch

from foam import machine

ZEN5 = {"model name": "AMD EPYC", "cpu family": "26", "model": "2", "stepping": "1",
        "flags": "fpu avx512f avx512_vp2intersect"}


def test_cpus_of_one_name_are_told_apart(monkeypatch):
    monkeypatch.setattr(machine, "_cpuinfo", lambda: ZEN5)
    zen5 = machine.arithmetic_fingerprint(torch.device("cpu"))
    assert zen5["cpu"] == "AMD EPYC (family 26, model 2, stepping 1)"
    monkeypatch.setattr(machine, "_cpuinfo", lambda: {**ZEN5, "cpu family": "25", "model": "17",
                                                      "flags": "fpu avx512f"})
    zen4 = machine.arithmetic_fingerprint(torch.device("cpu"))
    assert zen4["cpu"] == "AMD EPYC (family 25, model 17, stepping 1)"
    assert zen4["cpu_flags"] != zen5["cpu_flags"]
    assert set(zen4) == set(zen5) == {"cpu", "cpu_flags", "cpu_capability", "threads", "torch"}
    assert machine.fingerprint_differences(zen5, zen4) == [
        f"cpu: {zen5['cpu']} -> {zen4['cpu']}",
        f"cpu_flags: {zen5['cpu_flags']} -> {zen4['cpu_flags']}",
    ]
    assert machine.fingerprint_differences(zen5, zen5) == []


def test_flag_order_does_not_matter_and_no_cpuinfo_still_describes(monkeypatch):
    monkeypatch.setattr(machine, "_cpuinfo", lambda: ZEN5)
    first = machine.arithmetic_fingerprint(torch.device("cpu"))["cpu_flags"]
    reordered = {**ZEN5, "flags": "avx512_vp2intersect fpu avx512f"}
    monkeypatch.setattr(machine, "_cpuinfo", lambda: reordered)
    assert machine.arithmetic_fingerprint(torch.device("cpu"))["cpu_flags"] == first
    monkeypatch.setattr(machine, "_cpuinfo", dict)  # macOS, Windows: no /proc/cpuinfo
    assert machine.arithmetic_fingerprint(torch.device("cpu"))["cpu_flags"] == "unknown"
    assert machine.cpu_model()  # the platform's name, never empty
    assert "logical CPUs" in machine.describe()


def test_this_machines_cpuinfo_is_read():
    info = machine._cpuinfo()
    if not info:
        pytest.skip("no /proc/cpuinfo here")
    assert "cpu family" in info or "CPU implementer" in info or "model name" in info
    assert machine.cpu_model().startswith(info.get("model name", ""))

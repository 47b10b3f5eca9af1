"""The device runtime's per-device choices."""

import pyopencl as cl
import pytest

import shearwarp_cl.device as device
from shearwarp_cl.device import (FEW_COMPUTE_UNITS, POCL_AFFINITY_MARK, ROWS_PER_ITEM_CPU,
                                 ROWS_PER_ITEM_MANY_CORES, Runtime)


class _Device:
    def __init__(self, kind, units):
        self.type = kind
        self.max_compute_units = units


@pytest.mark.parametrize("kind, units, rows", [
    (cl.device_type.CPU, 2, ROWS_PER_ITEM_CPU),
    (cl.device_type.CPU, FEW_COMPUTE_UNITS, ROWS_PER_ITEM_CPU),
    (cl.device_type.CPU, FEW_COMPUTE_UNITS + 1, ROWS_PER_ITEM_MANY_CORES),
    (cl.device_type.CPU, 64, ROWS_PER_ITEM_MANY_CORES),
    (cl.device_type.GPU, 132, 1),
])
def test_rows_per_item_follows_the_device(kind, units, rows):
    # Tall bands where few threads share them, more bands for many threads, one row a
    # work-item on a GPU.
    runtime = Runtime(context=None, queue=None, device=_Device(kind, units))
    assert runtime.rows_per_item() == rows
    assert runtime.rows_per_item() == rows  # cached


def test_this_machine_uses_its_choice(runtime):
    units = runtime.device.max_compute_units
    if not runtime.is_cpu:
        assert runtime.rows_per_item() == 1
    else:
        assert runtime.rows_per_item() == (ROWS_PER_ITEM_CPU if units <= FEW_COMPUTE_UNITS
                                           else ROWS_PER_ITEM_MANY_CORES)


def _pin_with(monkeypatch, environ, cpus_allowed, cpus=4):
    """Run _pin_pocl_threads on a copy of ``environ`` in a process allowed ``cpus_allowed``
    of ``cpus`` CPUs; returns the environment it leaves."""
    env = dict(environ)
    monkeypatch.setattr(device.os, "environ", env)
    monkeypatch.setattr(device.os, "sched_getaffinity", lambda pid: set(range(cpus_allowed)))
    monkeypatch.setattr(device.os, "cpu_count", lambda: cpus)
    device._pin_pocl_threads()
    return env


def test_pocl_threads_pinned_on_a_whole_machine(monkeypatch):
    env = _pin_with(monkeypatch, {}, 4)
    assert env["POCL_AFFINITY"] == "1" and env[POCL_AFFINITY_MARK] == "1"


def test_a_restricted_process_is_not_pinned(monkeypatch):
    assert "POCL_AFFINITY" not in _pin_with(monkeypatch, {}, 1)


def test_a_restricted_child_of_a_pinned_parent_takes_the_pinning_back(monkeypatch):
    # `taskset -c 0 python ...` started from a process that pinned: PoCL's pinning would
    # spread the child's threads over every CPU again.
    parent = _pin_with(monkeypatch, {}, 4)
    child = _pin_with(monkeypatch, parent, 1)
    assert "POCL_AFFINITY" not in child and POCL_AFFINITY_MARK not in child
    # a child on the whole machine keeps it
    assert _pin_with(monkeypatch, parent, 4)["POCL_AFFINITY"] == "1"


@pytest.mark.parametrize("value", ["0", "1"])
def test_the_users_pocl_affinity_is_left_alone(monkeypatch, value):
    for allowed in (1, 4):
        env = _pin_with(monkeypatch, {"POCL_AFFINITY": value}, allowed)
        assert env == {"POCL_AFFINITY": value}

"""The device runtime's per-device choices."""

import pyopencl as cl
import pytest

from shearwarp_cl.device import (FEW_COMPUTE_UNITS, ROWS_PER_ITEM_CPU, ROWS_PER_ITEM_MANY_CORES,
                                 Runtime)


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

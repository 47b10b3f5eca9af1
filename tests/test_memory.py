"""Host-memory estimates: they bound what the host stages really allocate, and a render that
will not fit is refused up front, naming the knob and the estimate."""

import subprocess
import sys
import tracemalloc

import pytest

import shearwarp_cl.memory as memory
from shearwarp_cl import InputError, Renderer, Shading, demo_volume, preset
from shearwarp_cl.classify import classify_volume
from shearwarp_cl.resample import upsample_classified, upsampling_factors
from shearwarp_cl.rle import encode_axis


@pytest.mark.parametrize("tf_name", ["ct-bone", "ct-bone-color"])
@pytest.mark.parametrize("shading", [Shading(), None], ids=["shaded", "unshaded"])
@pytest.mark.parametrize("knobs", [(1, 1), (2, 1), (1, 2), (4, 2)])
def test_estimate_bounds_the_measured_peak(tf_name, shading, knobs):
    """Classification, resampling and one encoding of a 40³ volume, traced: the estimate is
    never below the peak, and not more than 2.5 times it."""
    volume = demo_volume(40)
    tf = preset(tf_name)
    factors = upsampling_factors(2, *knobs)
    tracemalloc.start()
    try:
        classified = classify_volume(volume, tf, shading)
        fine = upsample_classified(classified, factors)
        encode_axis(fine, 2, 0.05)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    estimate = memory.preprocessing_bytes(volume.shape, tf.channels, shading is not None, factors)
    assert peak <= estimate <= 2.5 * peak, (peak, estimate)


def test_renderer_refuses_what_will_not_fit(monkeypatch):
    monkeypatch.setattr(memory, "available_bytes", lambda: 200 * 10**6)
    volume = demo_volume(96)
    Renderer(volume, preset("ct-bone"))  # about 32 MB: fits
    with pytest.raises(InputError) as err:
        Renderer(volume, preset("ct-bone"), slice_interpolation=4, intermediate_scale=2)
    message = str(err.value)
    assert "96x96x96 volume with slice_interpolation=4 and intermediate_scale=2" in message
    assert "needs about" in message and "200 MB available" in message
    assert "lower slice_interpolation or intermediate_scale" in message


def test_frame_size_is_part_of_the_estimate(monkeypatch):
    monkeypatch.setattr(memory, "available_bytes", lambda: 10**9)
    memory.check_render((8, 8, 8), 1, True, size=(4096, 4096))  # 268 MB
    with pytest.raises(InputError, match="at 16384x16384 needs about 4.3 GB.*smaller image"):
        memory.check_render((8, 8, 8), 1, True, size=(16384, 16384))


def test_available_bytes_honours_an_address_space_limit():
    code = ("import resource; resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30)); "
            "from shearwarp_cl.memory import available_bytes; print(available_bytes())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True).stdout
    assert 0 < int(out) < 3 << 30


def test_describe_bytes():
    assert memory.describe_bytes(6.85e9) == "6.8 GB" or memory.describe_bytes(6.85e9) == "6.9 GB"
    assert memory.describe_bytes(310e6) == "310 MB"
    assert memory.describe_bytes(12) == "12 B"

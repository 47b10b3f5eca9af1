"""The kernels of a frame and of preprocessing use none of the OpenCL builtins that PoCL 3.0
compiles to out-of-line calls (kernels/plain_builtins.h says why and what they use instead).
The reference ray caster (raycast.cl) is not held to it."""

import re
from pathlib import Path

import numpy as np
import pytest

KERNELS = Path(__file__).resolve().parents[1] / "kernels"

#: The kernels of a frame -- compositing (every source and projection), the shade table, the
#: warp -- and the preprocessing kernels (gradients, classification, encoding).
CHECKED_KERNELS = ["composite_parallel.cl", "frame_tables.cl", "warp.cl", "preprocess.cl"]

#: Builtins seen as calls in the cached kernels (objdump). vload_half* / vstore_half* stay:
#: the float16 storage option has no plain equivalent in OpenCL C 1.2.
OUT_OF_LINE = re.compile(r"\b(vload\d+|vstore\d+|popcount|fmin|fmax|floor|ceil|sqrt|fma|mad|"
                         r"mix|clamp|select|rint)\s*\(")


def code_of(text: str) -> str:
    """``text`` without its comments."""
    return re.sub(r"/\*.*?\*/|//[^\n]*", " ", text, flags=re.S)


def sources_of(name: str, seen=None) -> dict:
    """Kernel source ``name`` and every header it includes (transitively), as name: code."""
    seen = {} if seen is None else seen
    if name in seen:
        return seen
    seen[name] = code_of((KERNELS / name).read_text())
    for header in re.findall(r'#include\s+"([^"]+)"', seen[name]):
        sources_of(header, seen)
    return seen


@pytest.mark.parametrize("kernel", CHECKED_KERNELS)
def test_kernels_use_no_out_of_line_builtins(kernel):
    sources = sources_of(kernel)
    assert "plain_builtins.h" in sources, f"{kernel} should include plain_builtins.h"
    found = {f"{name}: {match.group(1)}" for name, code in sources.items()
             if name != "plain_builtins.h" for match in OUT_OF_LINE.finditer(code)}
    assert not found, (f"{kernel} reaches builtins that PoCL leaves out of line: "
                       f"{sorted(found)}; use plain_builtins.h's LOAD / STORE / ifloor / SQRT instead")


def test_the_check_finds_a_builtin_and_skips_comments():
    assert OUT_OF_LINE.search(code_of("x = vload8(0, p); /* vstore4(a) */"))
    assert not OUT_OF_LINE.search(code_of("/* vload8(0, p) */ y = 1; // floor(x)"))
    assert not OUT_OF_LINE.search(code_of("i = ifloor(v); LOAD(float8, p);"))


SIGN_BITS_SOURCE = """
#include "plain_builtins.h"
__kernel void sign_bits(__global const int4 *masks, __global uint *bits)
{
    const int i = get_global_id(0);
    bits[i] = SIGN_BITS4(masks[i]);
}
"""


@pytest.mark.parametrize("plain", [False, True], ids=["native", "portable"])
def test_sign_bits4_gives_each_true_lane_its_bit(runtime, plain):
    """SIGN_BITS4 (movmskps on x86, the portable form elsewhere): bit l for lane l of a
    comparison's mask, over all 16 masks and other negative / non-negative ints."""
    import pyopencl as cl

    options = [f"-I{KERNELS}"] + (["-DPLAIN_SIGN_BITS=1"] if plain else [])
    program = cl.Program(runtime.context, SIGN_BITS_SOURCE).build(options)
    lanes = (np.arange(16)[:, None] >> np.arange(4)) & 1
    masks = np.concatenate([-lanes, np.where(lanes, -7, 5), np.where(lanes, -(2 ** 31), 2 ** 31 - 1)])
    masks = np.ascontiguousarray(masks, np.int32)
    want = np.tile((lanes << np.arange(4)).sum(axis=1), 3).astype(np.uint32)
    bits = np.empty(len(masks), np.uint32)
    mf = cl.mem_flags
    masks_buffer = cl.Buffer(runtime.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=masks)
    bits_buffer = cl.Buffer(runtime.context, mf.WRITE_ONLY, bits.nbytes)
    program.sign_bits(runtime.queue, (len(masks),), None, masks_buffer, bits_buffer)
    cl.enqueue_copy(runtime.queue, bits, bits_buffer)
    np.testing.assert_array_equal(bits, want)

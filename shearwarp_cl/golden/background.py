"""The background the oracles composite behind the volume, from its definition."""

from __future__ import annotations

import numpy as np

from ..errors import InputError

__all__ = ["premultiplied_background"]


def premultiplied_background(background) -> np.ndarray:
    """Straight gray ``(g,)``, opaque ``(r, g, b)`` or ``(r, g, b, a)`` in [0, 1] as float64
    premultiplied RGBA ``(a r, a g, a b, a)``. Written here again rather than taken from the
    renderer, so that a mistake in the renderer's conversion shows against the oracle."""
    values = np.asarray(background, dtype=np.float64).ravel()
    if values.size == 1:
        values = np.array([values[0], values[0], values[0], 1.0])
    elif values.size == 3:
        values = np.append(values, 1.0)
    if values.size != 4 or not np.all((values >= 0.0) & (values <= 1.0)):
        raise InputError(f"background {background!r} must be 1, 3 or 4 numbers in [0, 1]")
    return np.append(values[:3] * values[3], values[3])

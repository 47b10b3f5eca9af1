"""Image-error metrics for the speed/accuracy studies, and the views where shear-warp is weakest.

Images are premultiplied RGBA float arrays ``[H, W, 4]`` in [0, 1] (what the renderers
return); every metric runs over all four channels, alpha included, with a data range of 1.0.
PSNR and SSIM come from :mod:`skimage.metrics` (scikit-image, a test/benchmark dependency).
"""

from __future__ import annotations

import math

import numpy as np

from .errors import InputError

__all__ = ["image_error", "worst_case_views"]


def _check_image(name, image) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise InputError(f"{name} must be a NumPy array [H, W, 4], not {type(image).__name__}")
    if image.ndim != 3 or image.shape[-1] != 4:
        raise InputError(f"{name} has shape {image.shape}; expected [H, W, 4] premultiplied "
                         "RGBA, as the renderers return")
    if min(image.shape[:2]) < 1:
        raise InputError(f"{name} has shape {image.shape}: it is empty")
    if not (np.issubdtype(image.dtype, np.floating) or np.issubdtype(image.dtype, np.integer)):
        raise InputError(f"{name} has dtype {image.dtype}; expected float premultiplied RGBA")
    values = image.astype(np.float64)
    if not np.all(np.isfinite(values)):
        raise InputError(f"{name} contains NaN or Inf")
    return values


def image_error(image, reference) -> dict:
    """How far ``image`` is from ``reference``.

    Parameters
    ----------
    image, reference : ndarray, shape (H, W, 4)
        Premultiplied RGBA, values nominally in [0, 1].

    Returns
    -------
    dict
        ``rmse`` (root mean square difference over all pixels and channels), ``max_abs``
        (largest absolute difference), ``psnr`` (dB, ``20 log10(1 / rmse)``, ``inf`` for
        identical images) and ``ssim`` (mean structural similarity over the four channels,
        ``channel_axis=-1``, 7-pixel window, smaller where the image is smaller than 7 pixels
        a side), all with data range 1.0.
    """
    from skimage.metrics import peak_signal_noise_ratio, structural_similarity

    a = _check_image("image", image)
    b = _check_image("reference", reference)
    if a.shape != b.shape:
        raise InputError(f"image shape {a.shape} differs from reference shape {b.shape}; "
                         "render both at the same size")
    difference = a - b
    rmse = float(np.sqrt(np.mean(difference * difference)))
    if rmse == 0.0:
        psnr = math.inf  # skimage would divide by zero and warn
    else:
        psnr = float(peak_signal_noise_ratio(b, a, data_range=1.0))
    side = min(a.shape[:2])
    window = min(7, side if side % 2 else side - 1)
    if window < 3:
        raise InputError(f"image of shape {a.shape} is too small for SSIM; it needs at least "
                         "3x3 pixels")
    ssim = float(structural_similarity(b, a, data_range=1.0, channel_axis=-1, win_size=window))
    return {"rmse": rmse, "max_abs": float(np.abs(difference).max()), "psnr": psnr, "ssim": ssim}


#: The body-diagonal elevation: with azimuth 45 it views along (1, 1, 1), equally far from all
#: three principal axes.
_DIAGONAL_ELEVATION = math.degrees(math.atan(1.0 / math.sqrt(2.0)))


def worst_case_views() -> list[tuple[float, float]]:
    """Fixed ``(azimuth, elevation)`` pairs in degrees (:meth:`Camera.orbit`) for accuracy
    studies.

    Principal-axis views (0, 0), (90, 0), (0, 90), where shear-warp has no shear; 45° about one
    axis, (45, 0) and (0, 45), where the shear per slice is largest for that axis and the
    principal axis is about to switch; 45° about two axes, (45, 45); and the body diagonal
    (45, 35.26...), where the ray is equally far from all three axes, so the slices are crossed
    most obliquely (path length per slice sqrt(3)) and 2-D resampling aliases most.
    """
    return [
        (0.0, 0.0),
        (90.0, 0.0),
        (0.0, 90.0),
        (45.0, 0.0),
        (0.0, 45.0),
        (45.0, 45.0),
        (45.0, _DIAGONAL_ELEVATION),
    ]

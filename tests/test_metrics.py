"""Image-error metrics against hand-computed values."""

import math

import numpy as np
import pytest

from shearwarp_cl import InputError
from shearwarp_cl.metrics import image_error, worst_case_views


@pytest.fixture
def image(rng):
    return rng.uniform(0.0, 1.0, (24, 32, 4)).astype(np.float32)


def test_identical_images(image):
    error = image_error(image, image.copy())
    assert error == {"rmse": 0.0, "max_abs": 0.0, "psnr": math.inf, "ssim": 1.0}


def test_constant_offset():
    reference = np.full((16, 20, 4), 0.25)
    error = image_error(reference + 0.1, reference)
    assert error["rmse"] == pytest.approx(0.1)
    assert error["max_abs"] == pytest.approx(0.1)
    assert error["psnr"] == pytest.approx(20.0)  # 20 log10(1 / 0.1)
    # Constant images: zero variance and covariance, SSIM is the luminance term
    # (2 mu_x mu_y + C1) / (mu_x^2 + mu_y^2 + C1) with C1 = (0.01 * data range)^2.
    c1 = 0.01 ** 2
    expected = (2 * 0.35 * 0.25 + c1) / (0.35 ** 2 + 0.25 ** 2 + c1)
    assert error["ssim"] == pytest.approx(expected, rel=1e-6)


def test_single_pixel_difference(image):
    other = image.copy()
    other[3, 5, 2] += 0.5
    error = image_error(other, image)
    n = image.size
    assert error["rmse"] == pytest.approx(math.sqrt(0.25 / n), rel=1e-5)
    assert error["max_abs"] == pytest.approx(0.5, rel=1e-6)
    assert error["psnr"] == pytest.approx(10 * math.log10(n / 0.25), rel=1e-5)
    assert 0.9 < error["ssim"] < 1.0


def test_symmetric_in_its_distances(image, rng):
    other = np.clip(image + rng.normal(0, 0.05, image.shape), 0, 1).astype(np.float32)
    a, b = image_error(other, image), image_error(image, other)
    for key in ("rmse", "max_abs", "psnr"):
        assert a[key] == pytest.approx(b[key])


def test_small_images_use_a_smaller_window():
    reference = np.zeros((5, 4, 4))
    error = image_error(reference + 0.5, reference)
    assert error["rmse"] == pytest.approx(0.5)
    assert math.isfinite(error["ssim"])


@pytest.mark.parametrize("shape", [(8, 8), (8, 8, 3), (8, 8, 4, 1), (0, 8, 4)])
def test_bad_shapes(shape):
    with pytest.raises(InputError, match="shape"):
        image_error(np.zeros(shape), np.zeros(shape))


def test_bad_inputs():
    good = np.zeros((8, 8, 4))
    with pytest.raises(InputError, match="differs"):
        image_error(good, np.zeros((8, 9, 4)))
    with pytest.raises(InputError, match="NaN"):
        image_error(np.full((8, 8, 4), np.nan), good)
    with pytest.raises(InputError, match="NumPy"):
        image_error(good.tolist(), good)
    with pytest.raises(InputError, match="dtype"):
        image_error(good.astype(complex), good)
    with pytest.raises(InputError, match="small"):
        image_error(np.zeros((2, 8, 4)), np.zeros((2, 8, 4)))


def test_worst_case_views_fixed_list():
    views = worst_case_views()
    assert views == worst_case_views()
    assert (45.0, 45.0) in views
    for principal in ((0.0, 0.0), (90.0, 0.0), (0.0, 90.0)):
        assert principal in views
    assert all(isinstance(a, float) and isinstance(e, float) for a, e in views)

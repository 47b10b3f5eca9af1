"""Camera paths and transfer-function keyframes."""

import numpy as np
import pytest

from shearwarp_cl import Camera, TransferFunction, preset
from shearwarp_cl.batch.paths import blend_transfer, cameras, transfer_at, validate_path


def _path(kind, value, tmp_path=None):
    errors = []
    path = validate_path(kind, value, tmp_path, errors.append)
    assert not errors, errors
    return path


def _angles(cams):
    return [c._orbit for c in cams]


def test_full_turn_orbit_does_not_repeat_its_first_frame():
    cams = cameras("orbit", _path("orbit", {"frames": 36, "azimuth": [0, 360], "elevation": 20}))
    azimuths = [a for a, *_ in _angles(cams)]
    assert azimuths == pytest.approx(np.arange(36) * 10.0)
    assert all(e == 20.0 for _, e, _, _ in _angles(cams))


def test_partial_orbit_ends_on_its_last_angle_and_ramps_every_parameter():
    cams = cameras("orbit", _path("orbit", {"frames": 5, "azimuth": [0, 90],
                                            "elevation": [10, 30], "zoom": [1, 2]}))
    assert [c[0] for c in _angles(cams)] == pytest.approx([0, 22.5, 45, 67.5, 90])
    assert [c[1] for c in _angles(cams)] == pytest.approx([10, 15, 20, 25, 30])
    assert [c[3] for c in _angles(cams)] == pytest.approx([1, 1.25, 1.5, 1.75, 2])
    looped = cameras("orbit", _path("orbit", {"frames": 4, "azimuth": [0, 90], "endpoint": False}))
    assert [c[0] for c in _angles(looped)] == pytest.approx([0, 22.5, 45, 67.5])


def test_keyframes_interpolate_and_carry_missing_values():
    path = _path("keyframes", [{"frame": 0, "azimuth": 0, "zoom": 2},
                               {"frame": 4, "azimuth": 40, "elevation": 20},
                               {"frame": 6, "roll": 10}])
    assert path["frames"] == 7
    a = _angles(cameras("keyframes", path))
    assert [x[0] for x in a] == pytest.approx([0, 10, 20, 30, 40, 40, 40])
    assert [x[1] for x in a] == pytest.approx([0, 5, 10, 15, 20, 20, 20])
    assert [x[2] for x in a] == pytest.approx([0, 0, 0, 0, 0, 5, 10])
    assert all(x[3] == 2 for x in a)


def test_keyframes_must_increase():
    errors = []
    validate_path("keyframes", [{"frame": 3}, {"frame": 3}], None, errors.append)
    assert any("strictly increasing" in e for e in errors)


def test_matrices_from_npy(tmp_path):
    m = np.stack([Camera.orbit(a, 10).matrix((8, 9, 10), (1, 1, 1), (16, 16)) for a in (0, 30)])
    np.save(tmp_path / "views.npy", m)
    path = _path("matrices", "views.npy", tmp_path)
    cams = cameras("matrices", path)
    assert len(cams) == 2
    np.testing.assert_array_equal(cams[1].matrix((8, 9, 10), (1, 1, 1), (16, 16)), m[1])
    np.save(tmp_path / "bad.npy", np.zeros((2, 3, 3)))
    errors = []
    validate_path("matrices", "bad.npy", tmp_path, errors.append)
    assert errors and "[N, 4, 4]" in errors[0]


def test_blended_transfer_function_is_the_blend_of_the_two():
    f0 = TransferFunction([(0, 0.0), (100, 0.8)], color=[(0, (1, 0, 0)), (50, (0, 1, 0))])
    f1 = TransferFunction([(30, 0.2), (60, 0.0), (150, 1.0)], color=[(80, 0.5)])
    data = np.random.default_rng(1).uniform(-20, 170, size=(5, 6, 7)).astype(np.float32)
    for t in (0.0, 0.25, 0.5, 0.9, 1.0):
        ft = blend_transfer(f0, f1, t)
        a0, c0 = f0.classify(data)
        a1, c1 = f1.classify(data)
        at, ct = ft.classify(data)
        np.testing.assert_allclose(at, (1 - t) * a0 + t * a1, atol=1e-6)
        c1, ct = (np.repeat(c[..., None], 3, axis=-1) if c.ndim == 3 else c for c in (c1, ct))
        np.testing.assert_allclose(ct, (1 - t) * c0 + t * c1, atol=1e-6)


def test_transfer_at_holds_outside_the_keyframes():
    a, b = preset("ct-bone"), preset("ct-skin")
    keys = [(2, a), (6, b)]
    assert transfer_at(None, keys, 0) is a and transfer_at(None, keys, 2) is a
    assert transfer_at(None, keys, 9) is b
    middle = transfer_at(None, keys, 4)
    assert middle == blend_transfer(a, b, 0.5) and middle not in (a, b)
    assert transfer_at(a, [], 5) is a


def test_fov_ramps_in_an_orbit_and_between_keyframes():
    cams = cameras("orbit", _path("orbit", {"frames": 3, "azimuth": [0, 20], "fov": [0, 40]}))
    assert [c._lens[0] for c in cams] == pytest.approx([0, 20, 40])
    shape, size = (8, 9, 10), (16, 16)
    assert not cams[0].is_perspective and cams[2].is_perspective
    assert np.array_equal(cams[2].matrix(shape, (1, 1, 1), size),
                          Camera.orbit(20, fov=40).matrix(shape, (1, 1, 1), size))
    keyed = cameras("keyframes", _path("keyframes", [{"frame": 0, "fov": 20}, {"frame": 2, "fov": 60}]))
    assert [c._lens[0] for c in keyed] == pytest.approx([20, 40, 60])


@pytest.mark.parametrize("kind,value", [
    ("view", {"fov": 180}), ("view", {"fov": -5}), ("orbit", {"frames": 2, "fov": [0, 200]}),
    ("keyframes", [{"frame": 0, "fov": 190}]),
])
def test_fov_out_of_range_is_refused(kind, value):
    errors = []
    assert validate_path(kind, value, None, errors.append) is None
    assert any("fov" in e and "0 <= fov < 180" in e for e in errors), errors

"""Outputs made from finished frames: a movie (through imageio-ffmpeg, the ``movie`` extra) and
a contact sheet (every frame as a thumbnail on one image). Both read the frame files, so a
resumed run makes them from old and new frames alike, and both are written atomically.
"""

from __future__ import annotations

import contextlib
import importlib.util
import math
import os
import tempfile
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io import read_image, save_image

__all__ = ["write_movie", "write_contact_sheet", "movie_available"]

#: Widest contact sheet, in pixels.
SHEET_WIDTH = 2048


def movie_available() -> bool:
    """True when imageio-ffmpeg (the ``movie`` extra) is installed."""
    return importlib.util.find_spec("imageio_ffmpeg") is not None


def _rgb8(frame: np.ndarray) -> np.ndarray:
    """Premultiplied RGBA (or gray) -> RGB uint8 over black (premultiplied colour is exactly
    the colour over black)."""
    if frame.shape[2] == 1:
        frame = np.repeat(frame, 3, axis=2)
    rgb = frame[:, :, :3]
    return np.rint(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)


def write_movie(path: Path, frames: list, fps: float) -> None:
    """Encode the image files ``frames`` (in order) as an H.264 movie at ``fps``.

    Odd widths or heights are padded with one black column or row (yuv420p needs even
    sides). Needs the ``movie`` extra (``pip install 'shearwarp-cl[movie]'``).
    """
    try:
        import imageio_ffmpeg
    except ImportError:
        raise InputError(f"{path}: movies need imageio-ffmpeg; install the extra: pip install "
                         "'shearwarp-cl[movie]' (or drop movie from the job)") from None
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    first = read_image(frames[0])
    height, width = first.shape[:2]
    padded = (width + width % 2, height + height % 2)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        writer = imageio_ffmpeg.write_frames(tmp, padded, fps=fps, macro_block_size=2,
                                             quality=8, ffmpeg_log_level="error",
                                             output_params=["-y"])
        writer.send(None)
        for i, name in enumerate(frames):
            image = first if i == 0 else read_image(name)
            if image.shape[:2] != (height, width):
                raise InputError(f"{name}: is {image.shape[1]}x{image.shape[0]}, but the movie's "
                                 f"first frame is {width}x{height}")
            rgb = np.zeros((padded[1], padded[0], 3), dtype=np.uint8)
            rgb[:height, :width] = _rgb8(image)
            writer.send(rgb)
        writer.close()
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, (OSError, RuntimeError)):
            raise InputError(f"{path}: writing the movie failed ({exc})") from exc
        raise


def write_contact_sheet(path: Path, frames: list, bit_depth=None) -> None:
    """All ``frames`` as thumbnails on a grid (columns ~ sqrt(n), at most
    :data:`SHEET_WIDTH` pixels wide; each thumbnail an area average by a whole factor)."""
    images = [read_image(f) for f in frames]
    height, width, channels = images[0].shape
    columns = math.ceil(math.sqrt(len(images)))
    rows = math.ceil(len(images) / columns)
    factor = max(1, math.ceil(width * columns / SHEET_WIDTH))
    tw, th = -(-width // factor), -(-height // factor)
    sheet = np.zeros((rows * th, columns * tw, 4), dtype=np.float32)
    for i, image in enumerate(images):
        if image.shape != (height, width, channels):
            raise InputError(f"{frames[i]}: frame sizes differ; a contact sheet needs one size")
        if channels != 4:
            rgb = image if channels == 3 else np.repeat(image, 3, axis=2)
            image = np.concatenate([rgb, np.ones((height, width, 1), np.float32)], axis=2)
        pad = np.zeros((th * factor, tw * factor, 4), dtype=np.float32)
        pad[:height, :width] = image
        thumb = pad.reshape(th, factor, tw, factor, 4).mean(axis=(1, 3))
        r, c = divmod(i, columns)
        sheet[r * th:(r + 1) * th, c * tw:(c + 1) * tw] = thumb
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_image(path, sheet, bit_depth=bit_depth)

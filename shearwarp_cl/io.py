"""Reading volumes and writing images.

Volumes come in as :class:`~shearwarp_cl.volume.Volume` (array ``[z, y, x]``, spacing
``(dz, dy, dx)`` in mm) from ``.npy``, NRRD (``.nrrd``/``.nhdr``), NIfTI (``.nii``/``.nii.gz``)
or headerless raw files. Images go out through OpenImageIO as PNG, TIFF or OpenEXR.

Every file this module writes is written atomically: to a temporary file in the destination's
directory, then renamed over the destination, so a crash or an error never leaves a truncated
file, and an existing file at the destination stays untouched unless the write succeeds.
"""

from __future__ import annotations

import contextlib
import math
import os
import stat
import tempfile
from numbers import Integral
from pathlib import Path

import numpy as np

from .errors import InputError
from .volume import SUPPORTED_DTYPES, Volume

__all__ = ["load_volume", "save_image", "check_output_path", "read_image", "atomic_write_bytes",
           "atomic_write_text", "VOLUME_EXTENSIONS", "IMAGE_EXTENSIONS"]

VOLUME_EXTENSIONS = (".npy", ".nrrd", ".nhdr", ".nii", ".nii.gz", ".raw", ".bin", ".dat")
_RAW_EXTENSIONS = (".raw", ".bin", ".dat")

#: Image formats, each with its allowed bit depths and the default (first).
_IMAGE_FORMATS = {
    ".png": (8, 16),
    ".tif": (16, 8, 32),
    ".tiff": (16, 8, 32),
    ".exr": (16, 32),
}
IMAGE_EXTENSIONS = tuple(_IMAGE_FORMATS)

_HALF_MAX = 65504.0

# Length units NRRD ("space units") and NIfTI (xyzt_units) may declare, as mm per unit.
_MM_PER_UNIT = {"mm": 1.0, "millimeter": 1.0, "millimetre": 1.0, "cm": 10.0, "m": 1000.0,
                "meter": 1000.0, "metre": 1000.0, "um": 1e-3, "µm": 1e-3, "micron": 1e-3}

# Lossless (float64 → float32 is the one documented narrowing) conversions of loaded data.
_LOAD_CONVERSIONS = {np.dtype(np.float64): np.float32, np.dtype(np.int8): np.int16}


# --------------------------------------------------------------------------------------------
# helpers shared by readers and writers


def _as_path(path, what="path") -> Path:
    if isinstance(path, bytes):
        path = os.fsdecode(path)
    if not isinstance(path, (str, os.PathLike)):
        raise InputError(f"{what} must be a str or os.PathLike, got {type(path).__name__}: "
                         f"{path!r}")
    p = Path(path)
    if str(p) in ("", "."):
        raise InputError(f"{what} is empty; give a file name")
    return p


def _extension(p: Path) -> str:
    name = p.name.lower()
    if name.endswith(".nii.gz"):
        return ".nii.gz"
    return Path(name).suffix


def _check_readable(p: Path) -> None:
    if p.is_dir():
        raise InputError(f"{p}: is a directory, not a file; give the path of a file inside it")
    if not p.exists():
        hint = ""
        if p.parent.is_dir():
            near = sorted(q.name for q in p.parent.iterdir()
                          if q.is_file() and q.name.lower().startswith(p.name[:3].lower()))[:5]
            if near:
                hint = f"; files with a similar name there: {', '.join(near)}"
        elif not p.parent.exists():
            hint = f"; the directory {p.parent} does not exist either"
        raise InputError(f"{p}: no such file{hint}")


def _native(arr: np.ndarray) -> np.ndarray:
    if arr.dtype.byteorder not in ("=", "|"):
        arr = arr.astype(arr.dtype.newbyteorder("="))
    return arr


def _make_volume(p: Path, data: np.ndarray, spacing) -> Volume:
    data = _native(np.asarray(data))
    target = _LOAD_CONVERSIONS.get(data.dtype)
    if target is not None:
        data = data.astype(target)
    try:
        return Volume(data, spacing=spacing, name=p.name)
    except InputError as exc:
        raise InputError(f"{p}: {exc}") from exc


def _read_error(p: Path, kind: str, exc: BaseException) -> InputError:
    reason = str(exc) or type(exc).__name__
    return InputError(f"{p}: cannot read as {kind} ({type(exc).__name__}: {reason}); "
                      "check that the file is complete and really is that format")


# --------------------------------------------------------------------------------------------
# volumes


def load_volume(path, *, raw_shape=None, raw_dtype=None, raw_byte_order="little",
                raw_spacing=None, raw_offset=0) -> Volume:
    """Load a scalar volume from a file.

    The format follows the file name:

    - ``.npy``: a NumPy array already indexed ``[z, y, x]`` (loaded with
      ``allow_pickle=False``); spacing is `raw_spacing`, default 1 mm.
    - ``.nrrd``, ``.nhdr``: NRRD via pynrrd; the array comes out ``[z, y, x]``, spacing from
      ``space directions`` (length of each axis vector) or ``spacings``, 1 mm where absent,
      converted to mm where ``space units`` says so.
    - ``.nii``, ``.nii.gz``: NIfTI-1/2 via nibabel; the on-disk ``(x, y, z)`` array is transposed
      to ``[z, y, x]`` (a trailing size-1 time axis is dropped), spacing from the header's voxel
      sizes in mm. The on-disk dtype is kept unless the header scales the data (``scl_slope``,
      ``scl_inter`` not identity), in which case the scaled values are returned as float32. The
      affine is not applied: axes stay in on-disk index order.
    - ``.raw``, ``.bin``, ``.dat``, or any name when `raw_shape` is given: headerless voxels,
      described by the ``raw_*`` parameters.

    Loaded float64 data becomes float32 and int8 becomes int16; any other dtype outside uint8,
    uint16, int16 and float32 is an error (convert the file, or load it yourself and build a
    :class:`Volume` from ``data.astype(np.float32)``).

    Parameters
    ----------
    path : str or os.PathLike
        The file.
    raw_shape : tuple of 3 int, optional
        ``(nz, ny, nx)`` of a raw file, x varying fastest in the file. Required for raw files.
    raw_dtype : str or numpy dtype, optional
        Voxel type of a raw file: ``"uint8"``, ``"uint16"``, ``"int16"`` or ``"float32"``.
        Required for raw files.
    raw_byte_order : {"little", "big"}, optional
        Byte order of a raw file. Default ``"little"``.
    raw_spacing : tuple of 3 float, optional
        ``(dz, dy, dx)`` in mm for raw and ``.npy`` files (which carry none). Default 1 mm.
    raw_offset : int, optional
        Header bytes to skip at the start of a raw file. Default 0.

    Returns
    -------
    Volume
        The volume, named after the file.

    Raises
    ------
    InputError
        If the file is missing, is a directory, is unreadable or corrupt, has an unknown
        extension, holds unsupported data, or the raw parameters are missing, invalid or do not
        match the file size. The message names the path.
    """
    p = _as_path(path)
    ext = _extension(p)
    is_raw = raw_shape is not None or ext in _RAW_EXTENSIONS
    if not is_raw and ext not in VOLUME_EXTENSIONS:
        raise InputError(
            f"{p}: unknown volume file extension {ext or '(none)'!r}; supported are "
            f"{', '.join(VOLUME_EXTENSIONS)}. For a headerless file of any name pass "
            "raw_shape=(nz, ny, nx) and raw_dtype (and raw_byte_order, raw_offset, raw_spacing "
            "as needed)")
    if not is_raw:
        given = [name for name, value, default in (
            ("raw_dtype", raw_dtype, None), ("raw_byte_order", raw_byte_order, "little"),
            ("raw_offset", raw_offset, 0)) if value != default]
        if ext != ".npy" and raw_spacing is not None:
            given.append("raw_spacing")
        if given:
            raise InputError(
                f"{p}: {', '.join(given)} only apply to raw files, and a {ext} file describes "
                "itself; drop them (to override the spacing, build "
                "Volume(vol.data, spacing=...) from the loaded volume)")
    _check_readable(p)

    if is_raw:
        return _load_raw(p, raw_shape, raw_dtype, raw_byte_order, raw_spacing, raw_offset)
    if ext == ".npy":
        return _load_npy(p, raw_spacing)
    if ext in (".nrrd", ".nhdr"):
        return _load_nrrd(p)
    return _load_nifti(p)


def _load_npy(p: Path, spacing) -> Volume:
    try:
        data = np.load(p, allow_pickle=False)
    except MemoryError:
        raise
    except Exception as exc:
        if isinstance(exc, ValueError) and "pickle" in str(exc).lower():
            raise InputError(
                f"{p}: holds a pickled (object) array, which is not loaded for safety; save "
                "a plain numeric array with np.save(path, data.astype(np.float32))") from exc
        raise _read_error(p, "a NumPy .npy file", exc) from exc
    if not isinstance(data, np.ndarray):
        raise InputError(f"{p}: does not hold a single array; save one with np.save")
    return _make_volume(p, data, (1.0, 1.0, 1.0) if spacing is None else spacing)


def _nrrd_spacing(header: dict, ndim: int) -> tuple:
    spacing = [1.0] * ndim  # in file axis order (x, y, z, ...)
    directions = header.get("space directions")
    if directions is not None:
        for i, vec in enumerate(list(directions)[:ndim]):
            if vec is None:
                continue
            v = np.asarray(vec, dtype=float)
            if v.size and np.all(np.isfinite(v)):
                spacing[i] = float(np.linalg.norm(v))
    elif header.get("spacings") is not None:
        for i, value in enumerate(list(header["spacings"])[:ndim]):
            if value is not None and math.isfinite(float(value)):
                spacing[i] = abs(float(value))
    units = header.get("space units")
    if units is not None and directions is not None:
        scales = [_MM_PER_UNIT.get(str(u).strip().lower()) for u in units]
        if len(scales) == 3 and all(s is not None for s in scales) and len(set(scales)) == 1:
            spacing = [sp * scales[0] for sp in spacing]
    return tuple(reversed(spacing))


def _load_nrrd(p: Path) -> Volume:
    import nrrd

    try:
        data, header = nrrd.read(str(p), index_order="C")
    except MemoryError:
        raise
    except Exception as exc:
        raise _read_error(p, "NRRD", exc) from exc
    return _make_volume(p, data, _nrrd_spacing(header, data.ndim))


def _load_nifti(p: Path) -> Volume:
    import nibabel as nib

    try:
        img = nib.load(str(p))
        proxy = img.dataobj
        if hasattr(proxy, "get_unscaled"):
            data = np.asarray(proxy.get_unscaled())
            slope = float(getattr(proxy, "slope", 1.0))
            inter = float(getattr(proxy, "inter", 0.0))
        else:
            data, slope, inter = np.asarray(proxy), 1.0, 0.0
    except MemoryError:
        raise
    except Exception as exc:
        raise _read_error(p, "NIfTI", exc) from exc

    while data.ndim > 3 and data.shape[-1] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise InputError(
            f"{p}: NIfTI image has shape {tuple(img.shape)} in on-disk (x, y, z, ...) order; only "
            "3-D volumes (or 4-D with a single time point) can be loaded. Extract one volume, "
            "e.g. nibabel.funcs.four_to_three(img)[0], and save or pass that")
    if not (slope == 1.0 and inter == 0.0):
        # The header says stored integers are not the physical values; returning them raw
        # would silently misclassify, so apply the scaling as the NIfTI standard requires.
        if not (math.isfinite(slope) and math.isfinite(inter)):
            raise InputError(f"{p}: NIfTI scl_slope/scl_inter are not finite "
                             f"({slope}, {inter}); fix the header")
        data = data.astype(np.float32) * np.float32(slope) + np.float32(inter)

    zooms = [abs(float(z)) for z in img.header.get_zooms()[:3]]
    try:
        space_unit = img.header.get_xyzt_units()[0]
    except Exception:  # header without the units field (e.g. ANALYZE-like)
        space_unit = "unknown"
    zooms = [z * _MM_PER_UNIT.get(space_unit, 1.0) for z in zooms]
    return _make_volume(p, data.transpose(2, 1, 0), tuple(reversed(zooms)))


def _load_raw(p: Path, shape, dtype, byte_order, spacing, offset) -> Volume:
    missing = [n for n, v in (("raw_shape", shape), ("raw_dtype", dtype)) if v is None]
    if missing:
        raise InputError(
            f"{p}: a raw file needs {' and '.join(missing)}; pass e.g. "
            "load_volume(path, raw_shape=(nz, ny, nx), raw_dtype='int16'), plus "
            "raw_byte_order='big', raw_offset=<header bytes>, raw_spacing=(dz, dy, dx) as needed")
    try:
        shape = tuple(shape)
    except TypeError:
        raise InputError(f"{p}: raw_shape must be (nz, ny, nx), got {shape!r}") from None
    if len(shape) != 3 or not all(isinstance(n, Integral) and not isinstance(n, bool) and n > 0
                                  for n in shape):
        raise InputError(f"{p}: raw_shape must be three positive ints (nz, ny, nx), "
                         f"got {shape!r}")
    shape = tuple(int(n) for n in shape)
    try:
        dt = np.dtype(dtype)
    except TypeError:
        dt = None
    if dt is None or dt.newbyteorder("=") not in SUPPORTED_DTYPES or dt.byteorder not in "=|":
        raise InputError(
            f"{p}: raw_dtype {dtype!r} is not supported; use one of "
            f"{', '.join(d.name for d in SUPPORTED_DTYPES)} and give the byte order separately "
            "with raw_byte_order")
    if byte_order not in ("little", "big"):
        raise InputError(f"{p}: raw_byte_order must be 'little' or 'big', got {byte_order!r}")
    if not isinstance(offset, Integral) or isinstance(offset, bool) or offset < 0:
        raise InputError(f"{p}: raw_offset must be an int >= 0 (header bytes to skip), "
                         f"got {offset!r}")
    offset = int(offset)
    dt = dt.newbyteorder("<" if byte_order == "little" else ">")

    count = shape[0] * shape[1] * shape[2]
    expected = offset + count * dt.itemsize
    try:
        actual = p.stat().st_size
    except OSError as exc:
        raise _read_error(p, "a raw file", exc) from exc
    if actual != expected:
        raise InputError(f"{p}: file is {actual} bytes but raw_shape={shape}, raw_dtype="
                         f"{dt.name}, raw_offset={offset} need {expected} bytes"
                         f"{_raw_size_hint(shape, dt.itemsize, offset, actual)}")
    try:
        data = np.fromfile(p, dtype=dt, count=count, offset=offset)
    except MemoryError:
        raise
    except Exception as exc:
        raise _read_error(p, "a raw file", exc) from exc
    return _make_volume(p, data.reshape(shape), (1.0, 1.0, 1.0) if spacing is None else spacing)


def _raw_size_hint(shape, itemsize, offset, actual) -> str:
    hints = []
    payload = actual - offset
    if payload > 0 and payload % itemsize == 0:
        n = payload // itemsize
        ny, nx = shape[1], shape[2]
        if n % (ny * nx) == 0:
            hints.append(f"raw_shape=({n // (ny * nx)}, {ny}, {nx})")
        cube = round(n ** (1.0 / 3.0))
        if cube ** 3 == n and (cube,) * 3 != shape:
            hints.append(f"raw_shape=({cube}, {cube}, {cube})")
    header = actual - shape[0] * shape[1] * shape[2] * itemsize
    if header > 0 and header != offset:
        hints.append(f"raw_offset={header} (a header of that size)")
    if not hints:
        return ""
    return "; would fit: " + " or ".join(dict.fromkeys(hints))


# --------------------------------------------------------------------------------------------
# atomic writes


def _umask() -> int:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    # No race-free getter elsewhere; this is the documented way to read it.
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _check_writable_target(p: Path) -> Path:
    if p.is_dir():
        raise InputError(f"{p}: is a directory; give a file name inside it")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.exists():
        raise InputError(f"{p}: directory {parent} does not exist; create it first "
                         "(e.g. os.makedirs(dir, exist_ok=True))")
    if not parent.is_dir():
        raise InputError(f"{p}: {parent} is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"{p}: directory {parent} is not writable; choose another output "
                         "directory or fix its permissions")
    return parent


@contextlib.contextmanager
def _atomic_target(p: Path):
    """Yield a temporary path next to `p`; on success move it over `p`, on failure remove it.

    The temporary name keeps `p`'s extension because writers such as OpenImageIO choose the
    format from it.
    """
    parent = _check_writable_target(p)
    name = p.name
    ext = "".join(Path(name).suffixes[-1:])
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{name}.tmp-", suffix=ext, dir=parent)
    except OSError as exc:
        raise InputError(f"{p}: cannot create a file in {parent} ({exc.strerror or exc}); "
                         "choose another output directory or fix its permissions") from exc
    os.close(fd)
    try:
        yield tmp
        # mkstemp creates 0600; give the result the mode an ordinary open() would, or keep
        # the mode of the file being replaced.
        try:
            mode = stat.S_IMODE(os.stat(p).st_mode)
        except OSError:
            mode = 0o666 & ~_umask()
        os.chmod(tmp, mode)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, p)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError):
            raise InputError(f"{p}: write failed ({exc.strerror or exc}); the previous file, "
                             "if any, is unchanged") from exc
        raise
    # Make the rename itself durable; not all file systems allow fsync on a directory.
    with contextlib.suppress(OSError):
        dfd = os.open(parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


def atomic_write_bytes(path, data) -> None:
    """Write `data` to `path` atomically (temporary file in the same directory, then rename).

    Parameters
    ----------
    path : str or os.PathLike
        Destination file. Its directory must exist and be writable.
    data : bytes-like
        The complete file contents.

    Raises
    ------
    InputError
        If the directory is missing or not writable, `path` is a directory, `data` is not
        bytes-like, or the write fails. An existing file at `path` is then left unchanged.
    """
    p = _as_path(path)
    try:
        view = memoryview(data)
    except TypeError:
        raise InputError(f"{p}: data must be bytes-like, got {type(data).__name__}; "
                         "use atomic_write_text for str") from None
    with _atomic_target(p) as tmp:
        with open(tmp, "wb") as f:
            f.write(view)


def atomic_write_text(path, text, *, encoding="utf-8") -> None:
    """Write `text` to `path` atomically, encoded with `encoding` (newlines written as given).

    Parameters
    ----------
    path : str or os.PathLike
        Destination file. Its directory must exist and be writable.
    text : str
        The complete file contents.
    encoding : str, optional
        Text encoding, default UTF-8.

    Raises
    ------
    InputError
        As :func:`atomic_write_bytes`, or if `text` is not a str or cannot be encoded.
    """
    p = _as_path(path)
    if not isinstance(text, str):
        raise InputError(f"{p}: text must be a str, got {type(text).__name__}; "
                         "use atomic_write_bytes for bytes")
    try:
        data = text.encode(encoding)
    except (LookupError, UnicodeError) as exc:
        raise InputError(f"{p}: cannot encode text as {encoding!r}: {exc}") from exc
    atomic_write_bytes(p, data)


# --------------------------------------------------------------------------------------------
# images


def _check_image(p: Path, rgba) -> np.ndarray:
    try:
        img = np.asarray(rgba)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{p}: image must be a float array [H, W, 4], [H, W, 3] or [H, W]: "
                         f"{exc}") from exc
    if img.ndim == 2:
        img = img[:, :, np.newaxis]
    if img.ndim != 3 or img.shape[2] not in (1, 3, 4):
        raise InputError(f"{p}: image must have shape [H, W, 4] (premultiplied RGBA), "
                         f"[H, W, 3] or [H, W] (gray), got {img.shape}")
    if img.shape[0] == 0 or img.shape[1] == 0:
        raise InputError(f"{p}: image is empty, shape {img.shape}")
    if img.dtype.kind != "f":
        raise InputError(f"{p}: image dtype must be floating point in [0, 1], got "
                         f"{img.dtype}; convert e.g. with img.astype(np.float32) / 255")
    img = img.astype(np.float32, copy=False)
    finite = np.isfinite(img)
    if not finite.all():
        n_nan = int(np.count_nonzero(np.isnan(img)))
        n_inf = int(img.size - np.count_nonzero(finite) - n_nan)
        raise InputError(f"{p}: image contains {n_nan} NaN and {n_inf} Inf value(s); fix the "
                         "render or replace them, e.g. np.nan_to_num(img)")
    return img


def _quantise(x: np.ndarray, bits: int) -> np.ndarray:
    top = (1 << bits) - 1
    q = np.rint(np.clip(x, 0.0, 1.0) * np.float32(top))
    return q.astype(np.uint8 if bits == 8 else np.uint16)


def _image_target(path, bit_depth):
    """Validate an output image path and bit depth: ``(path, extension, bits)``."""
    p = _as_path(path)
    ext = _extension(p)
    if ext not in _IMAGE_FORMATS:
        raise InputError(f"{p}: unknown image extension {ext or '(none)'!r}; supported are "
                         f"{' '.join(IMAGE_EXTENSIONS)}")
    depths = _IMAGE_FORMATS[ext]
    if bit_depth is None:
        bits = depths[0]
    elif (isinstance(bit_depth, Integral) and not isinstance(bit_depth, bool)
          and int(bit_depth) in depths):
        bits = int(bit_depth)
    else:
        raise InputError(f"{p}: bit_depth={bit_depth!r} is not available for {ext}; use one of "
                         f"{', '.join(str(d) for d in sorted(depths))} (default {depths[0]})")
    _check_writable_target(p)
    return p, ext, bits


def check_output_path(path, bit_depth=None) -> None:
    """Raise :class:`InputError` now if :func:`save_image` could not write ``path`` -- so a
    long render does not end in an unwritable destination."""
    _image_target(path, bit_depth)


def save_image(path, rgba, *, bit_depth=None) -> None:
    """Write an image with OpenImageIO, atomically.

    Parameters
    ----------
    path : str or os.PathLike
        Destination; the extension picks the format: ``.png``, ``.tif``/``.tiff`` or ``.exr``.
        Its directory must exist and be writable.
    rgba : ndarray, shape (H, W, 4), (H, W, 3) or (H, W)
        Floating-point image, row 0 at the top. Four channels are premultiplied (associated)
        RGBA, the package's in-memory convention; three are RGB; two dimensions are gray.
    bit_depth : int, optional
        Bits per channel. PNG: 8 (default) or 16. TIFF: 8, 16 (default) or 32 (float).
        EXR: 16 (half float, default) or 32 (float).

    Notes
    -----
    PNG stores straight (unassociated) alpha, so RGBA is un-premultiplied here in float before
    quantisation (colour of fully transparent pixels becomes 0) and handed to OpenImageIO marked
    unassociated, which then writes it unchanged. TIFF stores the premultiplied values and marks
    the alpha channel associated; EXR stores premultiplied values, as the format defines.
    Integer formats clip to [0, 1] and round to the nearest level. EXR keeps values as they are
    (no clipping); half floats hold at most 65504 in magnitude.

    Raises
    ------
    InputError
        If the extension, array shape or dtype, or bit depth is not supported, the image has
        NaN or Inf, the directory is missing or not writable, or the write fails. An existing
        file at `path` is then left unchanged and no temporary file remains.
    """
    p, ext, bits = _image_target(path, bit_depth)
    img = _check_image(p, rgba)

    has_alpha = img.shape[2] == 4
    unassociated = False
    if ext == ".exr":
        fmt = "half" if bits == 16 else "float"
        if bits == 16:
            peak = float(np.max(np.abs(img)))
            if peak > _HALF_MAX:
                raise InputError(f"{p}: image holds {peak:g}, beyond the half-float range "
                                 f"(±{_HALF_MAX:g}); write with bit_depth=32")
        pixels = img
    elif bits == 32:
        fmt, pixels = "float", img
    else:
        if ext == ".png" and has_alpha:
            alpha = img[:, :, 3:4]
            with np.errstate(divide="ignore", invalid="ignore"):
                colour = np.where(alpha > 0, img[:, :, :3] / alpha, 0.0)
            img = np.concatenate([colour, alpha], axis=2)
            unassociated = True
        fmt, pixels = ("uint8" if bits == 8 else "uint16"), _quantise(img, bits)

    with _atomic_target(p) as tmp:
        _write_oiio(p, tmp, np.ascontiguousarray(pixels), fmt, unassociated)


def _write_oiio(p: Path, tmp: str, pixels: np.ndarray, fmt: str, unassociated: bool) -> None:
    import OpenImageIO as oiio

    h, w, c = pixels.shape
    spec = oiio.ImageSpec(w, h, c, fmt)
    if c == 4:
        spec.alpha_channel = 3
    if unassociated:
        # Tells OIIO the buffer already holds straight alpha, so it neither un-premultiplies
        # (its default for PNG, done on quantised values) nor re-marks the data.
        spec.attribute("oiio:UnassociatedAlpha", 1)
    out = oiio.ImageOutput.create(tmp)
    if out is None:
        raise InputError(f"{p}: OpenImageIO has no writer for it: {oiio.geterror()}")
    if not out.open(tmp, spec):
        raise InputError(f"{p}: cannot open for writing: {out.geterror()}")
    try:
        ok = out.write_image(pixels)
        error = "" if ok else out.geterror()
    finally:
        closed = out.close()
    if not ok:
        raise InputError(f"{p}: write failed: {error}")
    if not closed:
        raise InputError(f"{p}: write failed on close: {out.geterror()}")


def read_image(path, *, premultiplied=True) -> np.ndarray:
    """Read an image file through OpenImageIO.

    Parameters
    ----------
    path : str or os.PathLike
        Any format OpenImageIO reads (PNG, TIFF, EXR, ...). The first subimage is read.
    premultiplied : bool, optional
        If True (default) an alpha channel comes back associated (colour multiplied by alpha),
        the package's in-memory convention, whatever the file stores. If False it comes back
        straight (unassociated); colour of fully transparent pixels is then 0.

    Returns
    -------
    ndarray of float32, shape (H, W, C)
        Values scaled to [0, 1] for integer formats; float formats as stored.

    Raises
    ------
    InputError
        If the file is missing, a directory, or not a readable image.
    """
    import OpenImageIO as oiio

    p = _as_path(path)
    _check_readable(p)
    # Ask for the stored values untouched: OIIO's own premultiply on read works on the
    # quantised integers and loses precision at low alpha; doing it here in float does not.
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)
    inp = oiio.ImageInput.open(str(p), config)
    if inp is None:
        raise InputError(f"{p}: cannot read as an image ({oiio.geterror() or 'unknown format'})")
    try:
        spec = inp.spec()
        pixels = inp.read_image(0, 0, 0, spec.nchannels, "float")
        if pixels is None:
            raise InputError(f"{p}: cannot read image data ({inp.geterror()})")
    finally:
        inp.close()
    img = np.asarray(pixels, dtype=np.float32).reshape(spec.height, spec.width, spec.nchannels)
    a = spec.alpha_channel
    if 0 <= a < img.shape[2]:
        stored_straight = spec.get_int_attribute("oiio:UnassociatedAlpha", 0) == 1
        colour = [i for i in range(img.shape[2]) if i != a and i != spec.z_channel]
        alpha = img[:, :, a]
        if premultiplied and stored_straight:
            img[:, :, colour] *= alpha[:, :, np.newaxis]
        elif not premultiplied and not stored_straight:
            with np.errstate(divide="ignore", invalid="ignore"):
                img[:, :, colour] = np.where(alpha[:, :, np.newaxis] > 0,
                                             img[:, :, colour] / alpha[:, :, np.newaxis], 0.0)
    return img

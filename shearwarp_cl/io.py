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
import errno
import math
import os
import stat
import tempfile
import warnings
from numbers import Integral
from pathlib import Path

import numpy as np

from .errors import InputError, ShearWarpWarning
from .memory import check_fits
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


def _path_error(p: Path, exc: OSError) -> InputError:
    """An OSError about path `p` (too long, permission denied, ...) as a one-line InputError."""
    reason = exc.strerror or str(exc)
    if exc.errno == errno.ENAMETOOLONG:
        fix = "use a shorter file name (at most 255 bytes a name)"
    elif exc.errno in (errno.EACCES, errno.EPERM):
        fix = "fix its permissions or those of the directories above it, or use another path"
    else:
        fix = "check the path"
    return InputError(f"{_short(p)}: {reason}; {fix}")


def _short(p: Path) -> str:
    """`p` for a message, shortened in the middle when absurdly long."""
    text = str(p)
    return text if len(text) <= 200 else f"{text[:90]}...{text[-90:]} ({len(text)} characters)"


def _check_readable(p: Path) -> None:
    try:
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
        if not stat.S_ISREG(os.stat(p).st_mode):
            raise InputError(f"{p}: is not a regular file (a device, pipe or socket); give "
                             "the path of a file")
        with open(p, "rb"):
            pass
    except OSError as exc:
        raise _path_error(p, exc) from None


def _native(arr: np.ndarray) -> np.ndarray:
    if arr.dtype.byteorder not in ("=", "|"):
        arr = arr.astype(arr.dtype.newbyteorder("="))
    return arr


_FLOAT32 = np.finfo(np.float32)


def _check_float32_range(p: Path, data: np.ndarray) -> None:
    """Float64 data narrowed to float32: refuse values beyond its range, and report values so
    small that they become subnormal or zero (kernels may flush subnormals to zero)."""
    magnitude = np.abs(data)
    finite = np.isfinite(magnitude)
    if not finite.all():
        return  # Volume names the NaN and Inf voxels
    top = float(magnitude.max())
    if top > float(_FLOAT32.max):
        count = int(np.count_nonzero(magnitude > _FLOAT32.max))
        raise InputError(f"{p}: float64 values up to {top:.3g} exceed the float32 range "
                         f"(±{float(_FLOAT32.max):.3g}) the renderer works in ({count} voxel(s)); "
                         "rescale the data (e.g. divide by its maximum) and save it again")
    tiny = (magnitude < _FLOAT32.tiny) & (magnitude > 0)
    count = int(np.count_nonzero(tiny))
    if count == 0:
        return
    if count == int(np.count_nonzero(magnitude)):
        raise InputError(f"{p}: every nonzero float64 value is below {float(_FLOAT32.tiny):.3g} "
                         f"(largest {top:.3g}), which float32 holds only as subnormals or zero; "
                         "rescale the data (e.g. divide by its maximum) and save it again")
    warnings.warn(f"{p}: {count} float64 value(s) below {float(_FLOAT32.tiny):.3g} in magnitude "
                  "become subnormal or zero in float32; rescale the data if they matter",
                  ShearWarpWarning, stacklevel=4)


def _check_volume_memory(p: Path, nbytes: int, shape, dtype: np.dtype) -> None:
    """Refuse a volume whose voxels (and their float32 copy, for float64) will not fit."""
    need = nbytes * (1.5 if np.dtype(dtype) == np.float64 else 1.0)
    shape_text = "x".join(str(int(n)) for n in shape)
    check_fits(need, f"{p}: its {shape_text} {np.dtype(dtype).name} voxels",
               "crop or downsample the volume first, or check that the header's sizes are right")


def _make_volume(p: Path, data: np.ndarray, spacing) -> Volume:
    data = _native(np.asarray(data))
    target = _LOAD_CONVERSIONS.get(data.dtype)
    if target is not None:
        if data.dtype == np.float64:
            _check_float32_range(p, data)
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


#: What a file starts with, for naming a volume saved under the wrong extension.
_MAGIC = ((b"NRRD", "an NRRD file", ".nrrd"), (b"\x1f\x8b", "a gzip file (e.g. .nii.gz)", ".nii.gz"),
          (b"PK", "a zip archive (e.g. .npz)", ".npz"), (b"\x89PNG", "a PNG image", ".png"))


def _npy_header(p: Path):
    """``(shape, dtype)`` from a .npy header, refusing files that are not .npy at all."""
    with open(p, "rb") as f:
        magic = f.read(6)
        if magic != b"\x93NUMPY":
            f.seek(0)
            head = f.read(512)
            for start, kind, ext in _MAGIC:
                if head.startswith(start):
                    raise InputError(f"{p}: is {kind}, not a NumPy .npy file; rename it to {ext}")
            if len(head) >= 348 and head[344:347] in (b"n+1", b"ni1"):
                raise InputError(f"{p}: is a NIfTI file, not a NumPy .npy file; rename it to .nii")
            raise InputError(f"{p}: is not a NumPy .npy file (it does not start with the .npy "
                             "magic bytes); save the array with np.save, or give the file its "
                             "format's extension")
        f.seek(0)
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(f)
        else:
            shape, _, dtype = np.lib.format.read_array_header_2_0(f)
    return shape, dtype


def _load_npy(p: Path, spacing) -> Volume:
    try:
        shape, dtype = _npy_header(p)
    except InputError:
        raise
    except Exception as exc:
        if isinstance(exc, ValueError) and "pickle" in str(exc).lower():
            shape, dtype = None, None
        else:
            raise _read_error(p, "a NumPy .npy file", exc) from exc
    if dtype is not None and not dtype.hasobject:
        _check_volume_memory(p, math.prod(shape) * dtype.itemsize, shape, dtype)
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


#: Longest NRRD header read, in bytes; real headers are a few hundred.
NRRD_MAX_HEADER = 1 << 20
#: Chunk of compressed NRRD data inflated at a time.
_INFLATE_CHUNK = 1 << 20
_NRRD_TEXT = ("ascii", "text", "txt")
_NRRD_GZIP = ("gzip", "gz")
_NRRD_BZIP2 = ("bzip2", "bz2")


def _nrrd_header(p: Path, fh):
    """The parsed header of an open NRRD file and the offset of its data part.

    Reads at most :data:`NRRD_MAX_HEADER` bytes: a file with no end of header within them (a
    blank line, or the end of a detached header) is refused instead of read line by line."""
    import nrrd

    head = fh.read(NRRD_MAX_HEADER + 1)
    end = head.find(b"\n\n")
    crlf = head.find(b"\r\n\r\n")
    if crlf >= 0 and (end < 0 or crlf < end):
        text, offset = head[:crlf], crlf + 4
    elif end >= 0:
        text, offset = head[:end], end + 2
    elif len(head) <= NRRD_MAX_HEADER:
        text, offset = head, len(head)  # a detached header is all header
    else:
        raise InputError(f"{p}: no end of the NRRD header (a blank line) in its first "
                         f"{NRRD_MAX_HEADER} bytes; the file is not NRRD or is damaged")
    lines = text.decode("ascii", errors="replace").splitlines()
    header = nrrd.read_header(lines)
    return header, offset


def _nrrd_data_file(p: Path, header: dict):
    """The detached data file a header names, as a regular file's path, or None."""
    name = header.get("datafile", header.get("data file"))
    if name is None:
        return None
    name = str(name).strip()
    if name.upper().startswith("LIST") or len(name.split()) > 1:
        raise InputError(f"{p}: data file {name!r} is a list of files, which is not supported; "
                         "join them into one file")
    data_path = Path(name) if os.path.isabs(name) else p.parent / name
    try:
        st = os.stat(data_path)
    except OSError as exc:
        raise InputError(f"{p}: its data file {data_path} cannot be opened "
                         f"({exc.strerror or exc}); keep the header beside its data") from None
    if not stat.S_ISREG(st.st_mode):
        raise InputError(f"{p}: its data file {data_path} is not a regular file (a device, "
                         "pipe or directory); point 'data file' at the file holding the voxels")
    return data_path


def _nrrd_dtype(p: Path, header: dict) -> np.dtype:
    from nrrd.reader import _determine_datatype

    try:
        return np.dtype(_determine_datatype(header))
    except Exception as exc:
        raise _read_error(p, "NRRD", exc) from exc


def _inflate(p: Path, fh, decompressor, limit: int, what: str) -> bytearray:
    """Decompress the rest of ``fh`` (zlib or bz2), refusing as soon as the output would pass
    ``limit`` bytes: memory stays bounded by what the header describes."""
    out = bytearray()
    is_zlib = hasattr(decompressor, "unconsumed_tail")
    pending = b""
    while len(out) <= limit and not decompressor.eof:
        if is_zlib:
            if not pending:
                pending = fh.read(_INFLATE_CHUNK)
                if not pending:
                    break
            out += decompressor.decompress(pending, limit + 1 - len(out))
            pending = decompressor.unconsumed_tail
        else:
            pending = fh.read(_INFLATE_CHUNK) if decompressor.needs_input else b""
            if decompressor.needs_input and not pending:
                break
            out += decompressor.decompress(pending, max_length=limit + 1 - len(out))
    if len(out) > limit:
        raise InputError(f"{p}: the {what} data inflates to more than the {limit} bytes the "
                         "header's sizes and type describe; the header or the data is wrong")
    return out


def _load_nrrd(p: Path) -> Volume:
    """NRRD, reading no more than the header describes: sizes are checked before any voxel
    is read, compressed data is inflated with a bound, and data files must be regular."""
    try:
        fh = open(p, "rb")
    except OSError as exc:
        raise _path_error(p, exc) from None
    try:
        with fh:
            try:
                header, offset = _nrrd_header(p, fh)
            except InputError:
                raise
            except Exception as exc:
                raise _read_error(p, "NRRD", exc) from exc
            sizes = [int(n) for n in np.atleast_1d(header.get("sizes", []))]
            if not sizes or any(n <= 0 for n in sizes) or \
                    int(header.get("dimension", len(sizes))) != len(sizes):
                raise InputError(f"{p}: NRRD sizes {sizes} do not describe a volume (dimension "
                                 f"{header.get('dimension')}); fix the header")
            dtype = _nrrd_dtype(p, header)
            count = math.prod(sizes)
            nbytes = count * dtype.itemsize
            _check_volume_memory(p, nbytes, sizes[::-1], dtype)
            encoding = str(header.get("encoding", "")).lower()
            line_skip = int(header.get("lineskip", header.get("line skip", 0)))
            byte_skip = int(header.get("byteskip", header.get("byte skip", 0)))
            if line_skip < 0 or byte_skip < -1:
                raise InputError(f"{p}: line skip {line_skip} / byte skip {byte_skip} are "
                                 "invalid (line skip >= 0, byte skip >= -1)")
            data_path = _nrrd_data_file(p, header)
            source = open(data_path, "rb") if data_path is not None else fh
            with contextlib.ExitStack() as stack:
                if data_path is not None:
                    stack.enter_context(source)
                else:
                    source.seek(offset)
                for _ in range(line_skip):
                    line = source.readline(NRRD_MAX_HEADER + 1)
                    if len(line) > NRRD_MAX_HEADER:
                        raise InputError(f"{p}: a skipped line is longer than "
                                         f"{NRRD_MAX_HEADER} bytes; check 'line skip'")
                size = os.fstat(source.fileno()).st_size
                data = _nrrd_payload(p, source, size, encoding, byte_skip, count, dtype)
    except MemoryError:
        raise
    except InputError:
        raise
    except Exception as exc:
        raise _read_error(p, "NRRD", exc) from exc
    data = data.reshape(sizes[::-1])
    return _make_volume(p, data, _nrrd_spacing(header, data.ndim))


def _nrrd_payload(p: Path, source, size: int, encoding: str, byte_skip: int, count: int,
                  dtype: np.dtype) -> np.ndarray:
    """The voxels of an NRRD data part at ``source``'s position, in file order."""
    import bz2
    import zlib

    nbytes = count * dtype.itemsize
    if encoding == "raw":
        if byte_skip == -1:
            start = size - nbytes
        else:
            start = source.tell() + byte_skip
        available = size - start
        if start < 0 or available != nbytes:
            raise InputError(f"{p}: the raw data part is {max(available, 0)} bytes but the "
                             f"header's sizes and type need {nbytes}; the header or the data "
                             "is wrong (or 'byte skip' is)")
        source.seek(start)
        data = np.fromfile(source, dtype=dtype, count=count)
        if data.size != count:
            raise InputError(f"{p}: read {data.size} of {count} voxels; the file is truncated")
        return data
    if encoding in _NRRD_TEXT:
        if byte_skip > 0:
            source.seek(byte_skip, os.SEEK_CUR)
        # Each value takes at least two characters (a digit and a separator); a generous
        # 64 each bounds what is read.
        limit = 64 * count + 4096
        if size - source.tell() > limit:
            raise InputError(f"{p}: the text data part is {size - source.tell()} bytes, far "
                             f"more than {count} values need; the header or the data is wrong")
        text = source.read().decode("ascii", errors="replace")
        data = np.array(text.split()[:count + 1], dtype=np.float64).astype(dtype)
        if data.size != count:
            raise InputError(f"{p}: the text data holds {data.size} values but the header's "
                             f"sizes need {count}")
        return data
    if encoding in _NRRD_GZIP:
        decompressor = zlib.decompressobj(zlib.MAX_WBITS | 32)  # gzip or zlib header
    elif encoding in _NRRD_BZIP2:
        decompressor = bz2.BZ2Decompressor()
    else:
        raise InputError(f"{p}: NRRD encoding {encoding!r} is not supported; use raw, gzip, "
                         "bzip2 or ascii")
    skip = max(byte_skip, 0)
    limit = nbytes + skip if byte_skip >= 0 else 2 * nbytes + NRRD_MAX_HEADER
    raw = _inflate(p, source, decompressor, limit, encoding)
    start = skip if byte_skip >= 0 else len(raw) - nbytes
    if start < 0 or len(raw) - start != nbytes:
        raise InputError(f"{p}: the {encoding} data inflates to {len(raw)} bytes but the "
                         f"header's sizes and type need {nbytes}{f' after {skip} skipped' if skip else ''}; "
                         "the file is truncated or the header is wrong")
    return np.frombuffer(raw, dtype=dtype, count=count, offset=start)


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
    _check_nifti_scaling(p, img)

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


def _check_nifti_scaling(p: Path, img) -> None:
    """Refuse a non-finite ``scl_slope`` or ``scl_inter``: nibabel reads the header with its
    fixes applied, which turn them into "no scaling" without a word."""
    import nibabel as nib

    if "scl_slope" not in img.header:
        return
    with nib.openers.ImageOpener(str(p)) as f:
        raw = type(img.header).from_fileobj(f, check=False)
    slope, inter = float(raw["scl_slope"]), float(raw["scl_inter"])
    if slope == 0.0:  # the standard's "no scaling"
        return
    if not (math.isfinite(slope) and math.isfinite(inter)):
        raise InputError(f"{p}: NIfTI scl_slope/scl_inter are not finite ({slope}, {inter}), "
                         "so the voxel values are undefined; fix the header (scl_slope 0 or 1 "
                         "for no scaling, e.g. img.header.set_slope_inter(1, 0) in nibabel)")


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
    _check_volume_memory(p, count * dt.itemsize, shape, dt)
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


def _resolve_target(p: Path) -> Path:
    """The file a write to `p` replaces: `p`, or the final target of a symlink at `p` (so
    the link stays a link, as editors do it)."""
    try:
        if p.is_symlink():
            return Path(os.path.realpath(p))
    except OSError as exc:
        raise _path_error(p, exc) from None
    return p


def _check_writable_target(p: Path) -> Path:
    try:
        if p.is_dir():
            raise InputError(f"{p}: is a directory; give a file name inside it")
        parent = p.parent if str(p.parent) else Path(".")
        if not parent.exists():
            raise InputError(f"{_short(p)}: directory {_short(parent)} does not exist; create "
                             "it first (e.g. os.makedirs(dir, exist_ok=True))")
        if not parent.is_dir():
            raise InputError(f"{p}: {parent} is not a directory")
        if len(os.fsencode(p.name)) > _name_max(parent):
            raise OSError(errno.ENAMETOOLONG, os.strerror(errno.ENAMETOOLONG))
    except OSError as exc:
        raise _path_error(p, exc) from None
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"{p}: directory {parent} is not writable; choose another output "
                         "directory or fix its permissions")
    return parent


def _name_max(directory: Path) -> int:
    try:
        return int(os.pathconf(directory, "PC_NAME_MAX"))
    except (OSError, ValueError):
        return 255


#: Characters mkstemp adds to a temporary name, and the fixed parts of ours (".", ".tmp-").
_TEMP_OVERHEAD = 8 + 6


def _temp_prefix(name: str, ext: str, name_max: int) -> str:
    """``.NAME.tmp-`` with NAME cut (at a character boundary) so that the whole temporary name
    fits in ``name_max`` bytes: a legal 250-byte output name must stay writable."""
    room = name_max - _TEMP_OVERHEAD - len(os.fsencode(ext))
    encoded = os.fsencode(name)
    if len(encoded) > room:
        name = encoded[:max(room, 1)].decode("utf-8", errors="ignore") or "x"
    return f".{name}.tmp-"


@contextlib.contextmanager
def _atomic_target(p: Path):
    """Yield a temporary path next to `p`; on success move it over `p`, on failure remove it.

    The temporary name keeps `p`'s extension because writers such as OpenImageIO choose the
    format from it. When `p` is a symlink, its target is replaced and the link kept.
    """
    p = _resolve_target(p)
    parent = _check_writable_target(p)
    name = p.name
    ext = "".join(Path(name).suffixes[-1:])
    try:
        fd, tmp = tempfile.mkstemp(prefix=_temp_prefix(name, ext, _name_max(parent)),
                                   suffix=ext, dir=parent)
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


#: Bytes of float32 pixels converted and written at a time: big images go out by bands of
#: scanlines, so writing needs a few megabytes beyond the image itself.
_WRITE_BAND_BYTES = 8 << 20


def _bands(height: int, row_bytes: int):
    """``(y0, y1)`` bands of rows of at most :data:`_WRITE_BAND_BYTES` (at least one row)."""
    rows = max(1, _WRITE_BAND_BYTES // max(row_bytes, 1))
    for y0 in range(0, height, rows):
        yield y0, min(height, y0 + rows)


def _check_image(p: Path, rgba) -> np.ndarray:
    """The image as an ``[H, W, C]`` float array (not copied), checked band by band for NaN
    and Inf without a pixel-sized temporary."""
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
    n_nan = n_inf = 0
    for y0, y1 in _bands(img.shape[0], img.shape[1] * img.shape[2] * 4):
        band = img[y0:y1]
        finite = np.isfinite(band)
        if not finite.all():
            nan = int(np.count_nonzero(np.isnan(band)))
            n_nan += nan
            n_inf += int(band.size - np.count_nonzero(finite) - nan)
    if n_nan or n_inf:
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


def output_bit_depth(path, bit_depth=None) -> int:
    """The bits per channel :func:`save_image` writes ``path`` with (8 means a renderer can
    hand it 8-bit frames straight from its warp kernel: ``render(..., dtype="uint8")``)."""
    return _image_target(path, bit_depth)[2]


def _premultiplied_to_straight_uint8(band: np.ndarray) -> np.ndarray:
    """8-bit premultiplied RGBA to 8-bit straight alpha, rounded: ``c * 255 / a``."""
    alpha = band[:, :, 3:4].astype(np.uint32)
    colour = band[:, :, :3].astype(np.uint32) * 255
    safe = np.maximum(alpha, 1)
    straight = np.where(alpha > 0, np.minimum((colour + safe // 2) // safe, 255), 0)
    return np.concatenate([straight.astype(np.uint8), band[:, :, 3:4]], axis=2)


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
        Or a uint8 ``[H, W, 4]`` premultiplied frame (``Renderer.render(dtype="uint8")``):
        8-bit files take its values as they are (PNG un-premultiplies them in integers),
        other formats as ``value / 255``.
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
    if isinstance(rgba, np.ndarray) and rgba.dtype == np.uint8:
        if rgba.ndim != 3 or rgba.shape[2] != 4 or 0 in rgba.shape:
            raise InputError(f"{p}: a uint8 image must be premultiplied RGBA [H, W, 4] as "
                             f"render(dtype='uint8') gives, got {rgba.shape}")
        if bits == 8:
            straight = ext == ".png"
            pixels = _premultiplied_to_straight_uint8 if straight else np.ascontiguousarray
            with _atomic_target(p) as tmp:
                _write_oiio(p, tmp, rgba, pixels, "uint8", straight)
            return
        rgba = rgba.astype(np.float32) / np.float32(255.0)
    img = _check_image(p, rgba)

    has_alpha = img.shape[2] == 4
    unassociated = ext == ".png" and bits != 32 and has_alpha
    if ext == ".exr":
        fmt = "half" if bits == 16 else "float"
        if bits == 16:
            peak = max(float(np.max(np.abs(img[y0:y1])))
                       for y0, y1 in _bands(img.shape[0], img.shape[1] * img.shape[2] * 4))
            if peak > _HALF_MAX:
                raise InputError(f"{p}: image holds {peak:g}, beyond the half-float range "
                                 f"(±{_HALF_MAX:g}); write with bit_depth=32")
    elif bits == 32:
        fmt = "float"
    else:
        fmt = "uint8" if bits == 8 else "uint16"

    def band_pixels(band: np.ndarray) -> np.ndarray:
        band = band.astype(np.float32, copy=False)
        if fmt in ("half", "float"):
            return np.ascontiguousarray(band)
        if unassociated:
            alpha = band[:, :, 3:4]
            with np.errstate(divide="ignore", invalid="ignore"):
                colour = np.where(alpha > 0, band[:, :, :3] / alpha, 0.0)
            band = np.concatenate([colour, alpha], axis=2)
        return _quantise(band, bits)

    with _atomic_target(p) as tmp:
        _write_oiio(p, tmp, img, band_pixels, fmt, unassociated)


def _write_oiio(p: Path, tmp: str, img: np.ndarray, band_pixels, fmt: str,
                unassociated: bool) -> None:
    """Write ``img`` to ``tmp`` by bands of scanlines, each converted by ``band_pixels``."""
    import OpenImageIO as oiio

    h, w, c = img.shape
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
    ok, error = True, ""
    try:
        for y0, y1 in _bands(h, w * c * 4):
            if not out.write_scanlines(y0, y1, 0, band_pixels(img[y0:y1])):
                ok, error = False, out.geterror()
                break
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

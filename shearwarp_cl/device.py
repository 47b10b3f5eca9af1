"""OpenCL contexts, queues and programs: chosen once, built once per process.

Device choice follows PyOpenCL's convention: an explicit ``device`` argument wins, else the
``PYOPENCL_CTX`` environment variable (``"0"``, ``"0:1"``, ...), else the first device of the
first platform. A device can also be named by a case-insensitive substring of its name
(``"pthread"``, ``"nvidia"``).
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from importlib import resources

import numpy as np

from .errors import DeviceError, InputError

__all__ = ["Runtime", "get_runtime", "list_devices", "kernel_source"]

INSTALL_HINT = (
    "install an OpenCL driver: `pip install pocl-binary-distribution` (or this package's "
    "`[pocl]` extra) gives a CPU device through PoCL; GPU vendors ship their own ICD"
)

_RUNTIMES: dict = {}

#: Intermediate scanlines a compositing work-item on a CPU: each voxel row a band needs is
#: decoded once for the band, so taller bands decode fewer rows twice. Same images, bit for
#: bit, at every height. 8 against 4: CT and MRI heads at 512^2, shaded, gray and RGB, 6
#: interleaved sweeps of 15 frames on this 2-vCPU machine: compositing 2-8 % faster (MRI gray
#: 4.28 -> 3.97 ms); the octree source by instructions 9.41 / 8.70 M a frame. 16 against 8:
#: compositing instructions -1.3 % (CT head) and -1.2 % (MRI head), callgrind, 3 frames;
#: interleaved, 8 rounds of 10 frames: CT gray -8 / +1 %, CT RGB -1 %, MRI gray -3 / -9 %,
#: MRI RGB -6 %, perspective (fov 40) CT -8 %, MRI -3.5 %, the octree source CT -7 %, MRI -7 %.
#: 32 against 16, once the bands went to the threads through a queue (BAND_QUEUE of
#: kernels/composite_parallel.cl, so fewer, costlier bands no longer leave a thread idle),
#: 2-vCPU AMD EPYC VM, 512^2 shaded, 100 interleaved frames: compositing CT gray -1 %, MRI gray
#: -1 / -7 %, 256^3 phantom -4 %, CT RGB -2 %, MRI RGB -2 %, the octree source CT -2 %, MRI
#: -0.5 %, perspective (fov 40, alternating processes) MRI within 2 %; 48 against 32: +1 to
#: +7 % (the phantom -1 / +2 %); 96 against 48: CT head +9 to +14 %.
#: That is on 2 compute units; a CPU with more than FEW_COMPUTE_UNITS keeps 8 (a 400-row
#: intermediate image is then 50 bands, not 25, for its threads to share; not measured here).
ROWS_PER_ITEM_CPU = 32
ROWS_PER_ITEM_MANY_CORES = 8
FEW_COMPUTE_UNITS = 4


#: Set beside POCL_AFFINITY when this package set it, so that a child process (which inherits
#: both) can tell its parent's choice from its user's.
POCL_AFFINITY_MARK = "SHEARWARP_CL_SET_POCL_AFFINITY"


def _pin_pocl_threads() -> None:
    """Ask PoCL to pin its worker threads to the CPUs (POCL_AFFINITY=1) unless told otherwise.

    Measured on the 2-core machine of DESIGN.md: the compositing kernel's time varied from 2.0
    to 4.7 ms between runs as the scheduler moved PoCL's threads, against a steady 1.9-2.1 ms
    pinned. Left alone when the user set the variable; not set, or taken back when a parent
    process set it, where this process is restricted to fewer CPUs: PoCL's pinning overrides
    the restriction (a ``taskset -c 0`` child of a pinned parent ran on both cores). Must run
    before PoCL initialises.
    """
    inherited = os.environ.get(POCL_AFFINITY_MARK) == "1"
    if "POCL_AFFINITY" in os.environ and not inherited:
        return
    try:
        restricted = len(os.sched_getaffinity(0)) < (os.cpu_count() or 1)
    except (AttributeError, OSError):  # no sched_getaffinity on this platform
        return
    if restricted:
        if inherited:
            os.environ.pop("POCL_AFFINITY", None)
            os.environ.pop(POCL_AFFINITY_MARK, None)
    else:
        os.environ["POCL_AFFINITY"] = "1"
        os.environ[POCL_AFFINITY_MARK] = "1"


def _cl():
    _pin_pocl_threads()
    try:
        import pyopencl as cl
    except ImportError as exc:  # pragma: no cover - pyopencl is a hard dependency
        raise DeviceError(f"pyopencl is not importable ({exc}); `pip install pyopencl`") from exc
    return cl


def _no_icd_registered(cl) -> bool:
    """True when the ICD loader has no OpenCL driver to load at all.

    Asking the loader PyOpenCL bundles for platforms when it has none corrupted the heap here
    (glibc aborted the process after the error, about one run in three once OpenImageIO was
    loaded), so the empty case is recognised without calling it: no ``OCL_ICD_FILENAMES`` and
    no ``*.icd`` where the loader looks -- ``OCL_ICD_VENDORS`` (a directory or one file) if
    set, else /etc/OpenCL/vendors and the bundled loader's own folder (where the
    pocl-binary-distribution wheel registers PoCL).
    """
    if os.environ.get("OCL_ICD_FILENAMES"):
        return False
    vendors = os.environ.get("OCL_ICD_VENDORS") or os.environ.get("OPENCL_VENDOR_PATH")
    if vendors:
        folders = [vendors]
    else:
        folders = ["/etc/OpenCL/vendors", os.path.join(os.path.dirname(cl.__file__), ".libs")]
    for folder in folders:
        if os.path.isfile(folder):
            return False
        try:
            if any(name.endswith(".icd") for name in os.listdir(folder)):
                return False
        except OSError:
            continue
    return True


def _platforms():
    cl = _cl()
    if _no_icd_registered(cl):
        raise DeviceError(f"no OpenCL platform found (no OpenCL driver is registered); {INSTALL_HINT}")
    try:
        platforms = cl.get_platforms()
    except cl.Error as exc:
        raise DeviceError(f"no OpenCL platform found ({exc}); {INSTALL_HINT}") from None
    if not platforms:
        raise DeviceError(f"no OpenCL platform found; {INSTALL_HINT}")
    return platforms


def _pocl_cache_dir() -> str:
    """Where PoCL keeps its kernel cache: POCL_CACHE_DIR, else $XDG_CACHE_HOME/pocl, else
    ~/.cache/pocl."""
    if os.environ.get("POCL_CACHE_DIR"):
        return os.environ["POCL_CACHE_DIR"]
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "pocl")


def _writable_or_creatable(directory: str) -> bool:
    """Whether a file can be made in ``directory`` (created if missing, as PoCL would)."""
    import tempfile

    try:
        os.makedirs(directory, exist_ok=True)
        with tempfile.TemporaryFile(dir=directory):
            pass
    except OSError:
        return False
    return True


def _platform_devices(platform) -> list:
    try:
        return list(platform.get_devices())
    except Exception:  # a platform with no devices raises on some ICDs
        return []


def no_device_error(platforms) -> DeviceError:
    """Why the platforms offer no device, naming PoCL's cache directory when that is it: PoCL
    hides its CPU device when it cannot write its kernel cache."""
    names = ", ".join(p.name.strip() for p in platforms) or "none"
    if any("portable computing language" in p.name.lower() or "pocl" in p.name.lower()
           for p in platforms):
        cache = _pocl_cache_dir()
        if not _writable_or_creatable(cache):
            return DeviceError(f"PoCL offers no device because its kernel cache directory "
                               f"{cache} is not writable; set POCL_CACHE_DIR to a writable "
                               "directory (e.g. POCL_CACHE_DIR=/tmp/pocl-cache)")
    return DeviceError(f"the OpenCL platform(s) ({names}) offer no device; {INSTALL_HINT}")


def list_devices() -> list[dict]:
    """Every OpenCL device: its ``"platform:device"`` index, name, platform and memory.

    Raises
    ------
    DeviceError
        When there is no platform, or no platform offers a device (saying why when it can).
    """
    rows = []
    platforms = _platforms()
    for p_index, platform in enumerate(platforms):
        devices = _platform_devices(platform)
        for d_index, device in enumerate(devices):
            rows.append({
                "spec": f"{p_index}:{d_index}",
                "name": device.name.strip(),
                "platform": platform.name.strip(),
                "version": device.version.strip(),
                "compute_units": int(device.max_compute_units),
                "global_memory_bytes": int(device.global_mem_size),
                "max_allocation_bytes": int(device.max_mem_alloc_size),
            })
    if not rows:
        raise no_device_error(platforms)
    return rows


def _pick_device(spec):
    cl = _cl()
    if isinstance(spec, cl.Device):
        return spec
    if spec is None:
        spec = os.environ.get("PYOPENCL_CTX") or "0:0"
    spec = str(spec).strip()
    if not spec.replace(":", "").strip():
        raise InputError(f"device {spec!r} names no device; give 'P:D' (e.g. 0:0), a name "
                         "substring, or leave it out for the default")
    platforms = _platforms()
    if not any(_platform_devices(p) for p in platforms):
        raise no_device_error(platforms)
    parts = spec.split(":")
    if all(p.strip().isdigit() for p in parts if p.strip()) and 1 <= len(parts) <= 2:
        p_index = int(parts[0]) if parts[0].strip() else 0
        d_index = int(parts[1]) if len(parts) == 2 and parts[1].strip() else 0
        if p_index >= len(platforms):
            raise InputError(f"device {spec!r}: there is no platform {p_index}; "
                             f"`shearwarp-cl devices` lists {len(platforms)} platform(s)")
        devices = _platform_devices(platforms[p_index])
        if d_index >= len(devices):
            raise InputError(f"device {spec!r}: platform {p_index} has {len(devices)} device(s); "
                             "`shearwarp-cl devices` lists them")
        return devices[d_index]
    wanted = spec.lower()
    for platform in platforms:
        for device in _platform_devices(platform):
            if wanted in device.name.lower() or wanted in platform.name.lower():
                return device
    raise InputError(f"device {spec!r} matches no OpenCL device; `shearwarp-cl devices` lists them")


def kernel_directory() -> str:
    """The folder of the kernel sources, for the compiler's include path."""
    return str(resources.files("shearwarp_cl.kernels"))


def kernel_source(name: str) -> str:
    """The text of ``kernels/<name>`` (shipped as package data ``shearwarp_cl.kernels``)."""
    return resources.files("shearwarp_cl.kernels").joinpath(name).read_text()


@dataclass
class Runtime:
    """One device's context and profiling queue, and the programs built for it."""

    context: object
    queue: object
    device: object

    def __post_init__(self):
        self._programs = {}
        self._kernels = {}
        self._is_cpu = None
        self._rows_per_item = None
        self._max_allocation = None

    @property
    def description(self) -> str:
        return f"{self.device.name.strip()} ({self.device.platform.name.strip()})"

    def program(self, name: str, options=(), **defines):
        """``kernels/<name>`` built with ``-D KEY=VALUE`` for each define and the extra build
        ``options`` (a sequence of strings), once per process."""
        key = (name, tuple(options), tuple(sorted(defines.items())))
        if key not in self._programs:
            cl = _cl()
            flags = [f"-D{k}={int(v) if isinstance(v, (bool, np.bool_)) else v}"
                     for k, v in sorted(defines.items())]
            flags.extend(options)
            # Shared headers (#include "...") sit beside the kernels.
            flags.append(f"-I{kernel_directory()}")
            with warnings.catch_warnings():
                # PyOpenCL warns with the full build log when the compiler says anything.
                warnings.simplefilter("ignore", cl.CompilerWarning)
                try:
                    self._programs[key] = cl.Program(self.context, kernel_source(name)).build(flags)
                except cl.RuntimeError as exc:
                    raise DeviceError(f"building kernels/{name} with {' '.join(flags)} failed "
                                      f"on {self.description}: {exc}") from exc
        return self._programs[key]

    @property
    def is_cpu(self) -> bool:
        if self._is_cpu is None:  # asked several times a frame
            self._is_cpu = bool(self.device.type & _cl().device_type.CPU)
        return self._is_cpu

    def local_size(self, stage: str):
        """Work-group size for a stage's kernel, or None to let the driver choose.

        Measured on PoCL 3.0 (2-core pthread device, ct_head, 512x512): compositing runs
        2.3 ms with one work-item per group against 5-6 ms with PoCL's choice, because PoCL
        packs the divergent scanline loops of a group together; ray casting (steps 0.5 and
        0.125) varies by about 15 % between groups of 1x1 and 8x8 pixels, 8x1 never more than
        10 % off the best; the preprocessing kernels (one voxel scanline a work-item, 256³
        phantom) count runs in 11 ms with groups of 8, against 18 ms with 1, 15 ms with 64 and
        27 ms with PoCL's choice; the per-frame shade table (16385 entries at 14-bit normals,
        eight a work-item) runs 38 us in groups of 64 work-items, 40-41 us in groups of 8, 16
        or 128 (6 interleaved rounds of 30 builds, CT head's renderer). GPUs keep the driver's
        choice.
        """
        if not self.is_cpu:
            return None
        return _CPU_LOCAL_SIZES.get(stage)

    @staticmethod
    def launch_size(global_size, local_size) -> tuple:
        """``global_size`` rounded up to whole work-groups (OpenCL 1.2 requires it)."""
        if local_size is None:
            return tuple(global_size)
        if len(global_size) == 1:  # every frame's launches: no generator
            return (-(-global_size[0] // local_size[0]) * local_size[0],)
        return tuple(-(-g // l) * l for g, l in zip(global_size, local_size))

    def upload(self, array, what: str):
        """A read-only device copy of ``array``; ``what`` names it in an allocation error."""
        cl = _cl()
        array = np.ascontiguousarray(array)
        if array.size == 0:  # OpenCL has no empty buffers
            array = np.zeros(1, dtype=array.dtype)
        self.check_allocation(array.nbytes, what)
        return cl.Buffer(self.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
                         hostbuf=array)

    def rows_per_item(self) -> int:
        """Intermediate scanlines per compositing work-item: several on a CPU, where
        neighbouring scanlines then share voxel rows in cache (fewer on a CPU of many compute
        units, which needs more bands); one on a GPU, which needs the parallelism more."""
        if self._rows_per_item is None:  # asked every perspective frame
            if not self.is_cpu:
                self._rows_per_item = 1
            elif self.device.max_compute_units <= FEW_COMPUTE_UNITS:
                self._rows_per_item = ROWS_PER_ITEM_CPU
            else:
                self._rows_per_item = ROWS_PER_ITEM_MANY_CORES
        return self._rows_per_item

    def kernel(self, name: str, function: str, options=(), **defines):
        """The kernel ``function`` of :meth:`program`, one object per process (retrieving a
        kernel creates a new one each time in PyOpenCL)."""
        key = (name, function, tuple(options), tuple(sorted(defines.items())))
        if key not in self._kernels:
            self._kernels[key] = getattr(self.program(name, options, **defines), function)
        return self._kernels[key]

    @property
    def max_allocation(self) -> int:
        """The device's largest buffer, in bytes (asked every frame: a PyOpenCL query)."""
        if self._max_allocation is None:
            self._max_allocation = int(self.device.max_mem_alloc_size)
        return self._max_allocation

    def check_allocation(self, nbytes: int, what: str) -> None:
        """Refuse an allocation the device cannot make, before it fails deep inside OpenCL."""
        limit = self.max_allocation
        if nbytes > limit:
            raise DeviceError(f"{what} needs {nbytes / 2**20:.0f} MiB in one buffer but "
                              f"{self.description} allows {limit / 2**20:.0f} MiB; raise "
                              "min_voxel_opacity, crop the volume or use a larger device")


#: Runtime.local_size's work-groups on CPUs, by stage (a constant: asked twice a frame).
_CPU_LOCAL_SIZES = {"composite": (1,), "warp": (1,), "raycast": (8, 1), "preprocess": (8,),
                    "tables": (64,)}


def get_runtime(device=None) -> Runtime:
    """The shared :class:`Runtime` of ``device`` (see the module for how it is chosen)."""
    cl = _cl()
    chosen = _pick_device(device)
    key = chosen.int_ptr
    if key not in _RUNTIMES:
        try:
            context = cl.Context([chosen])
            queue = cl.CommandQueue(context, properties=cl.command_queue_properties.PROFILING_ENABLE)
        except cl.Error as exc:
            raise DeviceError(f"cannot open OpenCL device {chosen.name.strip()!r}: {exc}") from exc
        _RUNTIMES[key] = Runtime(context=context, queue=queue, device=chosen)
    return _RUNTIMES[key]

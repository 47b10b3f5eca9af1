"""What the benchmark scripts share: the run record, the environment, statistics, the data
folder, the synthetic volume, VolPack's inputs for a scene, and atomic result files.

Every results file (JSON or markdown) a script writes carries :func:`run_record`: the git commit
of the code that produced it (flagged when the package, kernels or bench scripts differ from
it), the UTC date and the command line.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
#: The real volumes: ``<repo>/../shared/data`` (the tests look in the same place).
DATA = REPO.parent / "shared" / "data"
RESULTS = HERE / "results"

sys.path.insert(0, str(HERE / "volpack"))
import volpack as vp  # noqa: E402

from shearwarp_cl.io import atomic_write_text  # noqa: E402

__all__ = ["DATA", "REPO", "RESULTS", "vp", "version", "git_commit", "run_record", "run_line",
           "environment",
           "stats", "write_json", "write_text", "proc_status_kb", "reset_peak_rss",
           "synthetic_volume", "volpack_inputs", "md_table"]


def version(dist: str) -> str | None:
    """Installed version of distribution ``dist``, or None."""
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def git_commit(root: Path = REPO) -> str | None:
    """HEAD of the checkout at ``root``, with " (modified)" when the package, kernels or bench
    scripts differ from it; None outside a git checkout."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=str(root), capture_output=True,
                              text=True, timeout=10)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "shearwarp_cl", "kernels",
                                "bench/*.py", "bench/volpack"],
                               cwd=str(root), capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return head.stdout.strip() + (" (modified)" if dirty.stdout.strip() else "")


def run_record(argv=None) -> dict:
    """The commit, UTC date and command of this run (put into every results file)."""
    argv = sys.argv if argv is None else argv
    return {
        "git_commit": git_commit(),
        "date_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join([Path(argv[0]).name if argv else "?"] + list(argv[1:])),
    }


def run_line(record: dict, script: str) -> str:
    """The first line of a markdown results file: which commit, when, what command."""
    return (f"_{script}: commit {record['git_commit']}, {record['date_utc']}, "
            f"`{record['command']}`_\n\n")


def environment(renderer=None) -> dict:
    """CPU, affinity, software versions, OpenCL environment variables, load average; with a
    ``Renderer``, its OpenCL device."""
    import pyopencl as cl

    env = {
        "cpu": vp.cpu_model(),
        "logical_cpus": os.cpu_count(),
        "affinity_cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "pyopencl": cl.VERSION_TEXT,
        "pocl_binary_distribution": version("pocl-binary-distribution"),
        "env": {k: os.environ[k] for k in ("PYOPENCL_CTX", "POCL_CACHE_DIR", "POCL_MAX_PTHREAD_COUNT",
                                            "POCL_CPU_MAX_CU_COUNT", "OMP_NUM_THREADS")
                if k in os.environ},
        "loadavg_start": list(os.getloadavg()),
    }
    if renderer is not None:
        dev = renderer.runtime.device
        env["device"] = renderer.device_name
        env["device_version"] = dev.version.strip()
        env["driver_version"] = dev.driver_version.strip()
        env["platform_version"] = dev.platform.version.strip()
        env["compute_units"] = int(dev.max_compute_units)
    return env


def stats(values) -> dict:
    """Median, min, p10, p90, max and count of ``values``."""
    a = np.asarray(values, dtype=np.float64)
    return {
        "median": float(np.median(a)),
        "min": float(a.min()),
        "p10": float(np.percentile(a, 10)),
        "p90": float(np.percentile(a, 90)),
        "max": float(a.max()),
        "n": int(a.size),
    }


def write_json(path, obj) -> None:
    """Write ``obj`` as indented JSON, atomically (temp file, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(obj, indent=1) + "\n")


def write_text(path, text: str) -> None:
    """Write ``text`` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, text)


def md_table(header, rows) -> str:
    """A markdown table from a header row and rows of cells (converted with ``str``)."""
    lines = ["| " + " | ".join(map(str, header)) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(map(str, r)) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def proc_status_kb(key: str) -> int | None:
    """A ``/proc/self/status`` field in kB (``VmRSS``, ``VmHWM``), or None."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return None


def reset_peak_rss() -> bool:
    """Reset VmHWM to the current RSS (Linux >= 4.0); False where not allowed."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def synthetic_volume(n: int):
    """The package's demo head phantom at ``n``^3 (int16 HU, 1 mm): the synthetic volume that
    both this renderer and the VolPack harness read (the harness as uint16 codes, value minus
    the minimum)."""
    from shearwarp_cl.volume import demo_volume

    return demo_volume(int(n))


def volpack_inputs(volume, tf):
    """VolPack's opacity table (re-indexed onto the harness's integer codes) and colour model
    (``vp.ColorModel``: gray or RGB, materials from the colour control points) for ``tf``."""
    dtype = volume.data.dtype
    _, quant = vp.quantize(volume.data)
    first = -32768 if dtype == np.int16 else 0
    opacity = vp.table_for_codes(tf.opacity_table(dtype), first, quant)
    color = vp.color_model(tf.color_points, quant)
    return opacity, color, quant

"""``shearwarp-cl``: render a volume to an image file, list OpenCL devices.

Every error a user can cause ends in one line on stderr and exit status 2 (3 for device
trouble), never a traceback; the output file is written atomically or not at all.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sys
import warnings

from .errors import DeviceError, InputError, ShearWarpError, ShearWarpWarning
from .factor import AXIS_NAMES, UNIT_SLICE_DEPTH

__all__ = ["main"]


def _parse_points(text: str, option: str):
    """``"V:A,V:A"`` -> [(V, A), ...]; colours may be ``V:g`` or ``V:r/g/b``."""
    if not text.strip():
        raise InputError(f"{option} {text!r} is empty; give at least one point VALUE:NUMBER, "
                         "e.g. 300:0,1000:0.9")
    points = []
    for item in text.split(","):
        value, sep, rest = item.strip().partition(":")
        if not sep:
            raise InputError(f"{option} {text!r}: each point must be VALUE:NUMBER, e.g. 300:0,1000:0.9")
        try:
            parts = [float(p) for p in rest.split("/")]
            points.append((float(value), parts[0] if len(parts) == 1 else tuple(parts)))
        except ValueError:
            raise InputError(f"{option} {text!r}: {item.strip()!r} is not VALUE:NUMBER") from None
    return points


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="shearwarp-cl",
        description="Shear-warp volume rendering with OpenCL kernels (CPU through PoCL, or GPU).")
    sub = parser.add_subparsers(dest="command", required=True)

    render = sub.add_parser("render", help="render a volume (the built-in demo when none is given)")
    render.add_argument("volume", nargs="?", help=".npy, .nrrd/.nhdr, .nii/.nii.gz or raw "
                        "(with --raw-shape); omit for the built-in demo head phantom")
    render.add_argument("-o", "--output", required=True, help="image file: .png, .tif/.tiff or .exr")
    # None marks "not given", so that --matrix can refuse orbit options given with it.
    render.add_argument("--azimuth", type=float, help="degrees (default 30)")
    render.add_argument("--elevation", type=float, help="degrees (default 20)")
    render.add_argument("--roll", type=float, help="degrees (default 0)")
    render.add_argument("--zoom", type=float, help="1 fits the volume (default)")
    render.add_argument("--fov", type=float, help="vertical field of view in degrees: a "
                        "perspective view (default 0: parallel)")
    render.add_argument("--distance", type=float, help="with --fov: eye distance from the volume "
                        "centre in mm (default: where the volume just fits at zoom 1)")
    render.add_argument("--matrix", help="16 comma-separated numbers, row by row: an explicit 4x4 "
                        "voxel-index-to-pixel matrix instead of the orbit angles")
    render.add_argument("--size", type=int, nargs=2, metavar=("W", "H"), default=(512, 512))
    tf = render.add_mutually_exclusive_group()
    tf.add_argument("--preset", help="transfer-function preset (see `shearwarp-cl presets`)")
    tf.add_argument("--opacity", help="opacity points VALUE:ALPHA,... in data units")
    render.add_argument("--color", help="with --opacity: colour points VALUE:GRAY or VALUE:R/G/B,...")
    render.add_argument("--no-shading", action="store_true", help="no lighting, no normals computed")
    render.add_argument("--min-voxel-opacity", type=float, default=0.05)
    render.add_argument("--max-ray-opacity", type=float, default=0.95)
    render.add_argument("--method", default="shear-warp", help="shear-warp (default) or raycast "
                        "(the reference ray caster, several times slower)")
    render.add_argument("--raycast-step", type=float, default=0.5,
                        help="ray-cast sample spacing in voxels (default 0.5)")
    render.add_argument("--raycast-classification", default="pre",
                        help="pre (interpolate classified voxels, like shear-warp) or post")
    render.add_argument("--voxel-precision", default="auto",
                        help="storage of classified voxels: auto (default: 8-bit records, "
                             "palette8 for colour, or float32 when --min-voxel-opacity < 0.01), "
                             "float32, float16, unorm8, palette8 (colour as the index of one "
                             "of 256 colours along the transfer function's curve)")
    render.add_argument("--slice-interpolation", type=int, default=1,
                        help="samples per slice along the ray: 1 (default), 2 or 4")
    render.add_argument("--intermediate-scale", type=int, default=1,
                        help="intermediate-image pixels per voxel: 1 (default) or 2")
    render.add_argument("--perspective-filter", default="auto",
                        help="with --fov: slice resampling, auto (default: bilinear down to "
                             "scale 0.5, the voxel-footprint tent below), bilinear or tent")
    render.add_argument("--perspective-unit-depth", type=float, default=UNIT_SLICE_DEPTH,
                        help="with --fov: where the slice of scale 1 lies, 0 (nearest the eye: "
                             "fastest) to 1 (farthest: finest); default %(default)g")
    render.add_argument("--classification", default="rle",
                        help="rle (default: classify and run-length encode once) or octree "
                             "(classify the raw volume on the fly; fast transfer-function "
                             "changes)")
    render.add_argument("--background", type=float, nargs="+", default=[0.0, 0.0, 0.0, 0.0],
                        help="gray, R G B or R G B A in [0, 1] (default transparent)")
    render.add_argument("--bit-depth", type=int, help="8 or 16 (PNG, TIFF), 16 or 32 (EXR, TIFF)")
    render.add_argument("--device", help="OpenCL device: 'P:D' index or a name substring "
                        "(default: PYOPENCL_CTX, else the first device)")
    render.add_argument("--spacing", type=float, nargs=3, metavar=("DZ", "DY", "DX"),
                        help="voxel spacing in mm, overriding the file's")
    render.add_argument("--raw-shape", type=int, nargs=3, metavar=("NZ", "NY", "NX"))
    render.add_argument("--raw-dtype", help="uint8, uint16, int16 or float32")
    render.add_argument("--raw-byte-order", choices=("little", "big"),
                        help="byte order of a raw file (default little)")
    render.add_argument("--raw-offset", type=int, help="header bytes to skip (default 0)")
    render.add_argument("--json", action="store_true",
                        help="print device, timings and encoding sizes as JSON on stdout")

    devices = sub.add_parser("devices", help="list the OpenCL devices")
    devices.add_argument("--json", action="store_true")
    sub.add_parser("presets", help="list the transfer-function presets")
    _add_batch_parser(sub)
    return parser


def _add_batch_parser(sub) -> None:
    batch = sub.add_parser("batch", help="render a TOML job file: camera paths, movies, resume, "
                           "local or Dask workers")
    batch.add_argument("job", help="the job file (.toml); see the README's job-file section")
    batch.add_argument("--check", action="store_true",
                       help="validate the job and print the plan; render nothing")
    batch.add_argument("--force", action="store_true",
                       help="render every frame, also those the manifest says are current")
    batch.add_argument("--quiet", action="store_true", help="no plan, no progress bar")
    batch.add_argument("--json", action="store_true", help="print the summary as JSON")
    batch.add_argument("--workers", type=int, default=1,
                       help="local worker processes, each with its own OpenCL context")
    batch.add_argument("--scheduler", help="Dask distributed scheduler, e.g. tcp://HOST:8786 "
                       "(the 'dask' extra); workers write to the shared output folder")
    batch.add_argument("--gather", action="store_true",
                       help="workers send the images back and this process writes them")
    batch.add_argument("--chunk", type=int, help="frames per chunk sent to a worker")
    batch.add_argument("--device", help="OpenCL device for every renderer ('P:D' or a name)")


def _batch(args) -> int:
    from .batch import describe, load_job, make_plan, run

    if args.check:
        job = load_job(args.job)
        plan = make_plan(job, tidy=False)
        if args.json:
            print(json.dumps({"ok": True, "frames": plan.frames, "to_render": plan.todo,
                              "plan": describe(plan, args.workers)}, indent=2))
        else:
            print(describe(plan, args.workers))
            print(f"{args.job}: ok")
        return 0
    from .batch import BatchInterrupted

    try:
        summary = run(args.job, force=args.force, workers=args.workers,
                      scheduler=args.scheduler, gather=args.gather, device=args.device,
                      chunk_size=args.chunk, progress=not args.quiet)
    except KeyboardInterrupt as exc:
        signum = exc.signum if isinstance(exc, BatchInterrupted) else 2
        print(f"shearwarp-cl: batch interrupted ({exc or 'SIGINT'}); every finished frame is "
              "recorded in its manifest: run the same command again to resume", file=sys.stderr)
        return 128 + signum
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
        return 0
    print(f"batch: {summary['rendered']} frame(s) rendered, {summary['skipped']} up to date, "
          f"{summary['seconds']:.1f} s ({summary['frames_per_second']:.2f} frames/s while "
          f"rendering) on {', '.join(summary['device']) or 'no device used'}")
    for name, entry in summary["renders"].items():
        made = ", ".join(f"{k} {v['path']}" + (" (up to date)" if v["skipped"] else "")
                         for k, v in entry["outputs"].items())
        print(f"  {name}: {entry['rendered']} rendered, {entry['skipped']} up to date; "
              f"manifest {entry['manifest']}" + (f"; {made}" if made else ""))
    return 0


def _load(args):
    from .io import load_volume
    from .volume import Volume, demo_volume

    # Only the raw options given are passed on: load_volume then refuses any that do not
    # apply (a raw option with a self-describing file, --raw-dtype without --raw-shape).
    raw = {name: value for name, value in (
        ("raw_shape", args.raw_shape), ("raw_dtype", args.raw_dtype),
        ("raw_byte_order", args.raw_byte_order), ("raw_offset", args.raw_offset))
        if value is not None}
    if args.volume is None:
        if raw:
            raise InputError(f"{', '.join('--' + k.replace('_', '-') for k in raw)} describe a "
                             "raw volume file, but none is given (the demo phantom is rendered "
                             "without one); give the file or drop them")
        volume = demo_volume(128)
    else:
        if "raw_dtype" in raw and "raw_shape" not in raw:
            raise InputError(f"--raw-dtype needs --raw-shape NZ NY NX: a raw file is only read "
                             f"with both (for {args.volume})")
        volume = load_volume(args.volume, **raw)
    if args.spacing is not None:
        volume = Volume(volume.data, spacing=tuple(args.spacing), name=volume.name)
    return volume


def _transfer_function(args, volume):
    from .transfer import TransferFunction, auto_transfer_function, preset

    if args.color is not None and args.opacity is None:
        raise InputError("--color needs --opacity (a preset brings its own colours)")
    if args.opacity is not None:
        color = _parse_points(args.color, "--color") if args.color is not None else None
        return TransferFunction(_parse_points(args.opacity, "--opacity"), color=color), "custom"
    if args.preset:
        return preset(args.preset), args.preset
    if args.volume is None:
        return preset("ct-bone"), "ct-bone"
    return auto_transfer_function(volume.data), "auto"


def _camera(args):
    from .camera import Camera

    orbit = {"--azimuth": args.azimuth, "--elevation": args.elevation, "--roll": args.roll,
             "--zoom": args.zoom, "--fov": args.fov, "--distance": args.distance}
    if args.matrix is None:
        defaults = {"--azimuth": 30.0, "--elevation": 20.0, "--roll": 0.0, "--zoom": 1.0,
                    "--fov": 0.0, "--distance": None}
        return Camera.orbit(*[defaults[k] if v is None else v for k, v in orbit.items()])
    given = [name for name, value in orbit.items() if value is not None]
    if given:
        raise InputError(f"--matrix gives the whole view; {', '.join(given)} would be ignored "
                         "with it: drop one or the other")
    try:
        values = [float(v) for v in args.matrix.replace(" ", "").split(",")]
    except ValueError:
        raise InputError(f"--matrix {args.matrix!r} must be 16 comma-separated numbers") from None
    if len(values) != 16:
        raise InputError(f"--matrix has {len(values)} numbers; it needs 16 (a 4x4 matrix, row by row)")
    return Camera.from_matrix([values[0:4], values[4:8], values[8:12], values[12:16]])


def _render(args) -> int:
    import time

    from .camera import validate_size
    from .io import check_output_path, output_bit_depth, save_image
    from .memory import check_render
    from .render import Renderer
    from .shading import Shading

    check_output_path(args.output, args.bit_depth)
    size = validate_size(args.size)
    camera = _camera(args)
    start = time.perf_counter()
    volume = _load(args)
    load_s = time.perf_counter() - start
    transfer_function, tf_name = _transfer_function(args, volume)
    # Before anything is built: the preprocessing and the frame must fit in memory.
    check_render(volume.shape, transfer_function.channels,
                 not args.no_shading or transfer_function.needs_gradient,
                 args.slice_interpolation if args.method == "shear-warp" else 1,
                 args.intermediate_scale if args.method == "shear-warp" else 1, size)
    renderer = Renderer(volume, transfer_function, shading=None if args.no_shading else Shading(),
                        min_voxel_opacity=args.min_voxel_opacity,
                        max_ray_opacity=args.max_ray_opacity, device=args.device,
                        background=args.background, method=args.method,
                        raycast_step=args.raycast_step,
                        raycast_classification=args.raycast_classification,
                        voxel_precision=args.voxel_precision,
                        slice_interpolation=args.slice_interpolation,
                        intermediate_scale=args.intermediate_scale,
                        classification=args.classification,
                        perspective_filter=args.perspective_filter,
                        perspective_unit_depth=args.perspective_unit_depth)
    # 8-bit files get 8-bit frames rounded by the warp kernel itself (a quarter of the bytes);
    # the ray caster renders float32 only.
    eight_bit = output_bit_depth(args.output, args.bit_depth) == 8 and args.method == "shear-warp"
    dtype = "uint8" if eight_bit else "float32"
    image = renderer.render(camera, size=size, dtype=dtype)
    first = dict(renderer.timings)
    save_image(args.output, image, bit_depth=args.bit_depth)
    if args.json:
        # The first frame paid for classification, encoding and kernel builds; a second
        # render of the same view gives the steady frame time.
        renderer.render(camera, size=tuple(args.size), dtype=dtype)
        steady = renderer.timings
        view = renderer.last_view
        report = {
            "device": renderer.device_name,
            "volume": {"name": volume.name, "shape_zyx": list(volume.shape),
                       "dtype": str(volume.dtype), "spacing_zyx_mm": list(volume.spacing)},
            "transfer_function": tf_name,
            "shading": not args.no_shading,
            "method": renderer.method,
            # A perspective ray cast has no factorization: null.
            "view": {"camera": repr(camera),
                     "principal_axis": view and AXIS_NAMES[view.axis],
                     "intermediate_size": view and list(view.intermediate_size)},
            "size": list(args.size),
            "min_voxel_opacity": renderer.min_voxel_opacity,
            "max_ray_opacity": renderer.max_ray_opacity,
            # what "auto" chose (the ray caster stores no encoding: null)
            "voxel_precision": (renderer.voxel_precision if renderer.method == "shear-warp"
                                else None),
            "timings": {
                "load_s": load_s,
                "preprocessing_s": renderer.preprocessing,
                "first_frame_ms": first["frame_ms"],
                **{k: v for k, v in steady.items() if k.endswith("_ms")},
            },
            "encoding_bytes": renderer.encoding_bytes,
            "output": str(args.output),
        }
        print(json.dumps(report, indent=2))
    else:
        print(f"wrote {args.output} ({args.size[0]}x{args.size[1]}, {tf_name}, "
              f"{first['frame_ms']:.0f} ms first frame on {renderer.device_name})")
    return 0


def _devices(args) -> int:
    from .device import list_devices  # raises DeviceError when there is no device

    rows = list_devices()
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    for row in rows:
        print(f"{row['spec']}  {row['name']}  [{row['platform']}, {row['version']}, "
              f"{row['compute_units']} compute units, {row['global_memory_bytes'] / 2**30:.1f} GiB]")
    return 0


def _presets() -> int:
    from .transfer import PRESETS

    for name in PRESETS:
        print(name)
    return 0


class _Terminated(BaseException):
    """Raised in the main thread by SIGTERM or SIGHUP, so that an atomic write in progress
    removes its temporary file on the way out, as it does for Ctrl-C."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _terminate(signum, frame):
    raise _Terminated(signum)


@contextlib.contextmanager
def _termination_signals():
    """SIGTERM and SIGHUP raise :class:`_Terminated` while the command runs."""
    wanted = [getattr(signal, name) for name in ("SIGTERM", "SIGHUP") if hasattr(signal, name)]
    try:
        previous = {s: signal.signal(s, _terminate) for s in wanted}
    except ValueError:  # not the main thread: leave the signals alone
        previous = {}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def _print_warning(message, category, filename, lineno, file=None, line=None):
    """Warnings as one line each on stderr, like the errors."""
    kind = "warning" if issubclass(category, ShearWarpWarning) else category.__name__
    print(f"shearwarp-cl: {kind}: {message}", file=sys.stderr)


def main(argv=None) -> int:
    parser = _build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "batch":
            return _batch(args)  # the batch runner handles its own signals and warnings
        with _termination_signals(), warnings.catch_warnings():
            warnings.showwarning = _print_warning
            if args.command == "render":
                return _render(args)
            if args.command == "devices":
                return _devices(args)
            return _presets()
    except _Terminated as exc:
        name = signal.Signals(exc.signum).name
        print(f"shearwarp-cl: {name} received; stopped, no output was written unless reported "
              "above", file=sys.stderr)
        return 128 + exc.signum
    except DeviceError as exc:
        print(f"shearwarp-cl: device error: {exc}", file=sys.stderr)
        return 3
    except ShearWarpError as exc:
        print(f"shearwarp-cl: error: {exc}", file=sys.stderr)
        return 2
    except MemoryError:
        print("shearwarp-cl: error: out of host memory; try a smaller volume or image size",
              file=sys.stderr)
        return 2
    except BrokenPipeError:
        # The reader went away (`shearwarp-cl batch --check JOB | head`): not an error of ours.
        # Point stdout at /dev/null so the interpreter's final flush cannot raise again.
        with contextlib.suppress(AttributeError, OSError, ValueError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + signal.SIGPIPE
    except OSError as exc:  # a file-system error no check above foresaw: still one line
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        print(f"shearwarp-cl: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("shearwarp-cl: interrupted; no output was written unless reported above", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""Running a plan: executors, progress, manifest records, movie and contact sheet, summary.

Executors all call :func:`~shearwarp_cl.batch.worker.render_chunk`:

- ``serial`` (default): in this process.
- ``local`` (``workers > 1``): that many spawned processes, each with its own OpenCL context,
  each keeping its Renderers between chunks; a worker whose parent dies exits within a second.
- ``dask`` (``scheduler="tcp://HOST:8786"`` or a ``client``): chunks are submitted to a Dask
  distributed cluster; workers write the frames to the (shared) output folder, or with
  ``gather`` send the images back for this process to write.

Only this process writes the manifests, one line per frame as its result arrives. SIGINT,
SIGTERM and SIGHUP stop the run between writes: a frame being written is abandoned (its
temporary file removed), every finished frame stays recorded.
"""

from __future__ import annotations

import collections
import contextlib
import os
import signal
import sys
import threading
import time
from pathlib import Path

from ..errors import DeviceError, InputError, ShearWarpError
from .job import Job, load_job, parse_job
from .manifest import remove_stale_temporaries, settings_hash
from .outputs import write_contact_sheet, write_movie
from .plan import Plan, chunks, describe, make_plan
from .worker import WRITING as worker_writing
from .worker import render_chunk, write_gathered

__all__ = ["run", "BatchInterrupted"]

#: How long to wait for a Dask scheduler to answer.
CONNECT_TIMEOUT = "10s"


class BatchInterrupted(KeyboardInterrupt):
    """SIGINT, SIGTERM or SIGHUP arrived; ``signum`` says which."""

    def __init__(self, signum):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


@contextlib.contextmanager
def _signals_raise():
    """Turn SIGTERM and SIGHUP (and SIGINT) into BatchInterrupted in the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise BatchInterrupted(signum)

    names = ("SIGINT", "SIGTERM", "SIGHUP")
    old = {}
    for name in names:
        sig = getattr(signal, name, None)
        if sig is not None:
            old[sig] = signal.signal(sig, handler)
    try:
        yield
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


# -- executors --------------------------------------------------------------------------------


def _serial(work, device, gather):
    for chunk in work:
        yield from render_chunk(chunk, write=True, device=device)


def _watch_parent(parent: int) -> None:
    """Exit this worker process when its parent is gone (it was killed)."""
    def loop():
        while True:
            if os.getppid() != parent:
                os._exit(1)
            time.sleep(0.5)
    threading.Thread(target=loop, daemon=True).start()


def _init_local_worker(parent: int) -> None:
    # The parent coordinates the stop: ignore terminal Ctrl-C here; SIGTERM (sent by the
    # parent when it stops) ends the process, after unwinding a frame being written.
    from .worker import exit_on_sigterm

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    exit_on_sigterm()
    _watch_parent(parent)


def _local(work, device, gather, workers):
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_init_local_worker, initargs=(os.getpid(),))
    unfinished = {}     # future -> its chunk, until the chunk's results are back
    finished = False
    try:
        queue = collections.deque(work)
        # Keep each worker two chunks ahead, no more: a stop then abandons little.
        while queue or unfinished:
            while queue and len(unfinished) < 2 * workers:
                chunk = queue.popleft()
                unfinished[pool.submit(render_chunk, chunk, not gather, device)] = chunk
            done, _ = wait(unfinished, return_when=FIRST_COMPLETED)
            for future in done:
                results = future.result()
                del unfinished[future]
                for result in results:
                    yield write_gathered(result) if gather else result
        finished = True
    finally:
        for future in unfinished:
            future.cancel()
        if not finished:
            # Stopped early (interrupt, error): end the workers now, not after their chunks.
            processes = list((getattr(pool, "_processes", None) or {}).values())
            for p in processes:
                with contextlib.suppress(Exception):
                    p.terminate()
            for p in processes:     # a worker stuck in a driver call gets SIGKILL
                with contextlib.suppress(Exception):
                    p.join(5)
                    if p.is_alive():
                        p.kill()
                        p.join(5)
            # A worker ended mid-write (the signal between its temporary file's creation and
            # the writer's own cleanup, or SIGKILL) leaves the temporary: with the workers
            # gone, remove those of every frame of the chunks not back.
            for chunk in unfinished.values():
                for task in chunk.frames:
                    with contextlib.suppress(OSError):
                        remove_stale_temporaries(Path(task.path))
        pool.shutdown(wait=True, cancel_futures=True)


def _dask(work, device, gather, scheduler, client):
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise InputError("--scheduler needs Dask distributed; install the extra: pip install "
                         "'shearwarp-cl[dask]'") from None
    own = client is None
    if own:
        try:
            client = Client(scheduler, timeout=CONNECT_TIMEOUT)
        except (OSError, TimeoutError) as exc:
            raise InputError(f"--scheduler {scheduler}: cannot reach the Dask scheduler ({exc}); "
                             "start one with `dask scheduler` and workers with `dask worker "
                             f"{scheduler}`") from None
    futures = []
    try:
        futures = [client.submit(render_chunk, chunk, not gather, device, pure=False)
                   for chunk in work]
        for future in as_completed(futures):
            for result in future.result():
                yield write_gathered(result) if gather else result
    finally:
        with contextlib.suppress(Exception):
            client.cancel(futures)
        if own:
            with contextlib.suppress(Exception):
                client.close()


# -- the run ----------------------------------------------------------------------------------


def _as_job(job) -> Job:
    if isinstance(job, Job):
        return job
    if isinstance(job, dict):
        return parse_job(job)
    if isinstance(job, (str, os.PathLike)):
        return load_job(job)
    raise InputError(f"job must be a job file path, a dict or a Job, not {type(job).__name__}")


def _finish_outputs(render, device) -> dict:
    """Movie and contact sheet of a render whose frames are all done; skipped when the manifest
    says they are current."""
    spec, manifest = render.spec, render.manifest
    frames = [Path(t.path) for t in render.tasks]
    made = {}
    checksums = [manifest.records.get(manifest.relative(f), {}).get("sha256") for f in frames]
    for kind, target in (("movie", spec.movie), ("contact_sheet", spec.contact_sheet)):
        if target is None:
            continue
        settings = settings_hash({"kind": kind, "frames": checksums,
                                  **({"fps": spec.fps} if kind == "movie" else {})})
        remove_stale_temporaries(target)
        if manifest.is_current(target, settings):
            made[kind] = {"path": str(target), "skipped": True}
            continue
        start = time.perf_counter()
        if kind == "movie":
            write_movie(target, frames, spec.fps)
        else:
            write_contact_sheet(target, frames)
        ms = (time.perf_counter() - start) * 1e3
        manifest.add(target, kind=kind, render=spec.name, settings=settings, device=device,
                     timings={"write_ms": ms})
        made[kind] = {"path": str(target), "skipped": False, "ms": ms}
    return made


def run(job, *, force=False, workers=1, scheduler=None, client=None, gather=False,
        device=None, chunk_size=None, progress=True, log=None) -> dict:
    """Run a batch job; return its summary.

    Parameters
    ----------
    job : path, dict or Job
        A TOML job file (see the README's job-file section), the dict it parses to, or a
        :class:`~shearwarp_cl.batch.job.Job`. Validated whole before anything renders.
    force : bool
        Render every frame, even those the manifest says are current.
    workers : int
        Local worker processes (1: this process).
    scheduler : str, optional
        Address of a Dask distributed scheduler, e.g. ``"tcp://host:8786"``.
    client : distributed.Client, optional
        An existing Dask client instead of ``scheduler``.
    gather : bool
        With Dask or local workers: workers return the images and this process writes them.
    device : str, optional
        OpenCL device for every renderer (see :mod:`shearwarp_cl.device`).
    chunk_size : int, optional
        Frames per chunk sent to a worker (default: about four chunks per worker and group).
    progress : bool
        Show a tqdm progress bar (frames, frames/s, ETA) on stderr, and the plan.
    log : callable, optional
        Receives the plan text and notes (default: print to stderr when ``progress``).

    Returns
    -------
    dict
        ``frames``, ``rendered``, ``skipped``, ``seconds``, ``frames_per_second``, ``device``,
        ``executor``, ``plan`` (text) and ``renders`` (per render: frames, rendered, skipped,
        manifest, built structures, movie and contact sheet).

    Raises
    ------
    InputError
        For a job with errors (nothing rendered), or a failed write (the run stops; the
        manifest lists exactly the frames finished before it).
    KeyboardInterrupt
        On SIGINT, SIGTERM or SIGHUP (as :class:`BatchInterrupted`), after recording every
        finished frame.
    """
    if log is None:
        log = (lambda text: print(text, file=sys.stderr, flush=True)) if progress else (
            lambda text: None)
    if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
        raise InputError(f"workers={workers!r} must be a whole number >= 1")
    if chunk_size is not None and (not isinstance(chunk_size, int) or isinstance(chunk_size, bool)
                                   or chunk_size < 1):
        raise InputError(f"chunk_size={chunk_size!r} must be a whole number of frames >= 1")
    if scheduler is not None and workers > 1:
        raise InputError("give either --workers (local processes) or --scheduler (Dask), not both")
    job = _as_job(job)
    start = time.perf_counter()
    with _signals_raise():
        plan = make_plan(job, force=force)
        executor = ("dask" if scheduler is not None or client is not None else
                    "local" if workers > 1 else "serial")
        text = describe(plan, workers=workers)
        log(text)
        summary = _execute(plan, executor, workers, scheduler, client, gather, device,
                           chunk_size, progress)
    summary.update(plan=text, executor=executor, seconds=time.perf_counter() - start)
    return summary


def _execute(plan: Plan, executor, workers, scheduler, client, gather, device, chunk_size,
             progress) -> dict:
    from tqdm import tqdm

    work = chunks(plan, chunk_size, workers)
    for folder in sorted({Path(t.path).parent for r in plan.renders for t in r.todo}):
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"{folder}: cannot create the output folder "
                             f"({exc.strerror or exc}); change the pattern or fix the "
                             "folder") from None
    if executor == "serial":
        results = _serial(work, device, gather)
    elif executor == "local":
        results = _local(work, device, gather, workers)
    else:
        results = _dask(work, device, gather, scheduler, client)
    by_name = {r.spec.name: r for r in plan.renders}
    per_render = {r.spec.name: {"frames": len(r.tasks), "rendered": 0,
                                "skipped": len(r.tasks) - len(r.todo),
                                "manifest": str(r.manifest.path), "built": {}, "outputs": {}}
                  for r in plan.renders}
    devices = set()
    render_ms = []
    bar = tqdm(total=plan.todo, unit="frame", disable=not progress or plan.todo == 0,
               file=sys.stderr, dynamic_ncols=True, smoothing=0.1)
    frames_start = time.perf_counter()
    try:
        for result in results:
            render = by_name[result["render"]]
            render.manifest.add(Path(result["path"]), kind="frame", render=result["render"],
                                frame=result["frame"], settings=result["settings"],
                                sha256=result["sha256"], device=result["device"],
                                worker=result["worker"],
                                timings={k: round(v, 3) for k, v in result["timings"].items()})
            entry = per_render[result["render"]]
            entry["rendered"] += 1
            built = entry["built"].setdefault(result["worker"], {})
            built.update({k: v for k, v in result["built"].items() if k != "encodings"})
            built["encodings"] = sorted(set(built.get("encodings", []))
                                        | set(result["built"]["encodings"]))
            devices.add(result["device"])
            render_ms.append(result["timings"].get("render_ms", 0.0))
            bar.update(1)
        frames_seconds = time.perf_counter() - frames_start
        bar.close()
        for render in plan.renders:
            device_name = next(iter(devices), None)
            per_render[render.spec.name]["outputs"] = _finish_outputs(render, device_name)
    except ShearWarpError as exc:
        bar.close()
        done = sum(e["rendered"] for e in per_render.values())
        kind = DeviceError if isinstance(exc, DeviceError) else InputError
        raise kind(f"{exc}\nthe batch stopped: {done} frame(s) finished in this run are "
                   "recorded in the manifests; fix the cause and run the job again to "
                   "resume") from None
    except BaseException:
        bar.close()
        # A frame this process was writing when a signal came leaves no temporary file.
        for path in worker_writing:
            remove_stale_temporaries(Path(path))
        raise
    finally:
        with contextlib.suppress(BaseException):
            results.close()  # stops the executor: cancels and ends its workers
        for render in plan.renders:
            render.manifest.close()
    rendered = sum(e["rendered"] for e in per_render.values())
    return {
        "frames": plan.frames, "rendered": rendered, "skipped": plan.frames - plan.todo,
        "frames_per_second": rendered / frames_seconds if rendered and frames_seconds > 0 else 0.0,
        "frame_seconds": frames_seconds,
        "median_render_ms": sorted(render_ms)[len(render_ms) // 2] if render_ms else None,
        "device": sorted(devices), "workers": workers,
        "renders": per_render,
    }

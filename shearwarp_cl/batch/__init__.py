"""Batch rendering: TOML job files, camera and transfer-function paths, resume, parallel runs.

``shearwarp-cl batch JOB.toml`` or :func:`run`::

    from shearwarp_cl.batch import run
    summary = run("examples/ct_head_orbit.toml")       # resumes: finished frames are skipped

One module per concern: :mod:`.job` (the job file and its validation), :mod:`.paths` (camera
paths, transfer-function keyframes), :mod:`.plan` (groups, what is built, estimates),
:mod:`.manifest` (the JSON-lines record of finished files), :mod:`.worker` (rendering a chunk
of frames, wherever it runs), :mod:`.outputs` (movie, contact sheet) and :mod:`.runner`
(executors, progress, summary). Batch sits above the renderer: nothing below imports it.
"""

from .job import Job, JobError, load_job, parse_job
from .plan import describe, make_plan
from .runner import BatchInterrupted, run

__all__ = ["run", "load_job", "parse_job", "make_plan", "describe", "Job", "JobError",
           "BatchInterrupted"]

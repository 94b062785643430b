"""Tasks for the workers in tests (imported by name there: tests/ is a package)."""

from __future__ import annotations

import os
from pathlib import Path

from diagd.fleet.task import LogJob, run_job


def die_once(job: LogJob) -> dict:
    """Kill the worker process the first time it runs a log whose name has "die"."""
    flag = Path(job.fs_path + ".died")
    if "die" in Path(job.fs_path).name and not flag.exists():
        flag.write_text(str(os.getpid()))
        os._exit(1)
    return run_job(job)


def always_die(job: LogJob) -> dict:
    """Kill the worker each time it runs a log whose name has "die"."""
    if "die" in Path(job.fs_path).name:
        os._exit(1)
    return run_job(job)

"""Entry point of a cluster job: ``python -m pipeline.job <signature>.request.json`` (written by pipeline.cluster).

Re-creates the stage task from the request and computes it in this process with ``task.run_here(job_id=...)`` into
the shared partial folder (resuming from its checkpoint). Progress goes to ``<signature>.progress`` for the waiting
Luigi worker to relay. Only the project's own tasks can be named: the stage classes ``pipeline`` exports, plus those
of the modules listed in ``SURFACESPLAT_TASK_MODULES`` (comma-separated; set by whoever starts the jobs, e.g. the
test suite for its tiny tasks). Exit status 0 when the stage is complete, 1 when it failed (traceback in the job
log), 2 when the request is refused.
"""
from __future__ import annotations

import importlib
import json
import logging
import os
import sys
import traceback
from pathlib import Path
from typing import Any, Optional

import pipeline
from pipeline.base import StageTask
from pipeline.cluster import JobFiles

logger = logging.getLogger("pipeline")

TRUSTED_MODULES_ENV = "SURFACESPLAT_TASK_MODULES"


class RequestError(ValueError):
    """A request names a task that is not one of the project's."""


def task_class(module: str, name: str) -> type[StageTask]:
    """The stage class ``module.name`` if it is one of the project's (see the module docstring); nothing else is
    imported."""
    exported = getattr(pipeline, name, None) if name in pipeline.__all__ else None
    if isinstance(exported, type) and issubclass(exported, StageTask) and exported.__module__ == module:
        return exported
    trusted = [m.strip() for m in os.environ.get(TRUSTED_MODULES_ENV, "").split(",") if m.strip()]
    if module in trusted:
        cls = getattr(importlib.import_module(module), name, None)
        if isinstance(cls, type) and issubclass(cls, StageTask) and cls.__module__ == module:
            return cls
    raise RequestError(f"task {module}.{name} is not one of the project's stage tasks (those exported by pipeline"
                       f"{', or in ' + ', '.join(trusted) if trusted else ''})")


def load_task(request: dict[str, Any]) -> Any:
    """The task described by a request (only one of the project's task classes, see :func:`task_class`)."""
    return task_class(str(request["module"]), str(request["class"])).from_str_params(request["params"])


def progress_writer(path: Path) -> tuple[Any, Any]:
    """(set_progress_percentage, set_status_message) replacements that write ``path`` atomically as JSON."""
    state: dict[str, Any] = {"percent": 0, "message": ""}

    def write() -> None:
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(state))
        os.replace(tmp, path)

    def set_percent(percent: int) -> None:
        state["percent"] = int(percent)
        write()

    def set_message(message: str) -> None:
        state["message"] = str(message)
        write()

    return set_percent, set_message


def main(argv: Optional[list[str]] = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m pipeline.job REQUEST.json", file=sys.stderr)
        return 2
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    job_id = os.environ.get("SLURM_JOB_ID")
    try:
        request = json.loads(Path(args[0]).read_text())
        os.chdir(request.get("cwd") or os.getcwd())
        try:
            task = load_task(request)
        except RequestError as e:
            print(f"pipeline.job: error: {args[0]}: {e}", file=sys.stderr)
            return 2
        if task.signature != request.get("signature", task.signature):
            raise RuntimeError(f"signature {task.signature} here, {request['signature']} at submission: "
                               "the code or config differs between the submitting host and this node")
        if task.folder.is_complete():
            logger.info("%s: already complete in %s", type(task).__name__, task.folder.root)
            return 0
        progress = JobFiles(task.folder.root).progress
        task.set_progress_percentage, task.set_status_message = progress_writer(progress)
        logger.info("%s: Slurm job %s on %s", type(task).__name__, job_id, os.uname().nodename)
        task.run_here(job_id=job_id)
    except Exception:
        traceback.print_exc()
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

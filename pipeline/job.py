"""Entry point of a cluster job: ``python -m pipeline.job <signature>.request.json`` (written by pipeline.cluster).

Re-creates the stage task from the request and computes it in this process with ``task.run_here(job_id=...)`` into
the shared partial folder (resuming from its checkpoint). Progress goes to ``<signature>.progress`` for the waiting
Luigi worker to relay. Exit status 0 when the stage is complete, 1 when it failed (traceback in the job log).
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

from pipeline.cluster import JobFiles

logger = logging.getLogger("pipeline")


def load_task(request: dict[str, Any]) -> Any:
    """The task described by a request (its module is imported by name, with the request's import path)."""
    for path in reversed(request.get("sys_path", [])):
        if path not in sys.path:
            sys.path.insert(0, path)
    cls = getattr(importlib.import_module(request["module"]), request["class"])
    return cls.from_str_params(request["params"])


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
        task = load_task(request)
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

"""Bad input reaches the user as one line: ``surfacesplat: error: <file or key>: <what is wrong>``, exit code 2.

An ``InputError`` or ``ConfigError`` raised anywhere in the Luigi layer is *reported* once: one line on stderr, the
full traceback appended to ``<workdir>/surfacesplat.log`` (and printed too when verbose). Luigi logs the same error
again with its own traceback (a failed ``complete()``, ``requires()`` or ``run()``); ``OneLineFilter`` on Luigi's
logger drops those records, and Luigi's chatter after the first bad input (the execution summary), so the console
shows the one line. Both ``surfacesplat run`` and ``luigi --module pipeline ...`` go through here: the checks run
while Luigi schedules (``StageTask.check_inputs``), and luigi.cfg maps a scheduling error to exit code 2.
"""
from __future__ import annotations

import logging
import os
import sys
import time
import traceback
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import luigi

from pipeline.config import ConfigError
from stages.common import InputError

BAD_INPUT = (InputError, ConfigError)
LOG_NAME = "surfacesplat.log"  # in the workdir: every run's log, with the full traceback of each bad input
PREFIX = "surfacesplat: error: "

# SURFACESPLAT_VERBOSE=1 (or `surfacesplat run --verbose`) also prints the traceback of a bad input on the console.
_state: dict[str, Any] = {"verbose": os.environ.get("SURFACESPLAT_VERBOSE", "") == "1", "reported": []}


def set_verbose(verbose: bool) -> None:
    _state["verbose"] = verbose


def reset() -> None:
    """Forget the bad inputs reported so far (one CLI invocation each)."""
    _state["reported"] = []


def reported() -> list[str]:
    """One-line messages of the bad inputs reported since the last ``reset()``."""
    return list(_state["reported"])


def one_line(exc: BaseException) -> str:
    """The error's message on a single line."""
    return " ".join(str(exc).split())


def log_path(workdir: str | Path) -> Path:
    return Path(workdir) / LOG_NAME


def report(exc: BaseException, workdir: str | Path) -> None:
    """Print a bad input once as one line on stderr; append its traceback to the workdir's log."""
    message = one_line(exc)
    if message in _state["reported"]:
        return
    _state["reported"].append(message)
    trace = "".join(traceback.format_exception(exc))
    try:
        path = log_path(workdir)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "a") as fh:
            fh.write(f"{time.strftime('%Y-%m-%dT%H:%M:%S%z')} bad input: {message}\n{trace}\n")
    except OSError:  # an unwritable workdir must not hide the error itself
        pass
    if _state["verbose"]:
        print(trace, file=sys.stderr, end="")
    print(PREFIX + message, file=sys.stderr, flush=True)


@contextmanager
def reporting(workdir: str | Path) -> Iterator[None]:
    """Report a bad input raised inside the block (then let it propagate)."""
    try:
        yield
    except BAD_INPUT as e:
        report(e, workdir)
        raise


class OneLineFilter(logging.Filter):
    """Drops Luigi's records of reported bad inputs (their tracebacks) and, after one, Luigi's INFO chatter."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        if isinstance(exc, BAD_INPUT):  # a failed run(): reported by the FAILURE event that Luigi fires next
            return False
        messages = _state["reported"]
        if not messages:
            return True
        text = record.getMessage()
        if any(m in " ".join(text.split()) for m in messages):
            return False
        return record.levelno >= logging.WARNING or bool(_state["verbose"])


def _on_failure(task: luigi.Task, exc: BaseException) -> None:
    if isinstance(exc, BAD_INPUT):
        report(exc, getattr(task, "workdir", "."))


def install() -> None:
    """Filter Luigi's logger and report bad inputs that fail a task's run() or requires() (once per process)."""
    log = logging.getLogger("luigi-interface")
    if not any(isinstance(f, OneLineFilter) for f in log.filters):
        log.addFilter(OneLineFilter())
        luigi.Task.event_handler(luigi.Event.FAILURE)(_on_failure)
        luigi.Task.event_handler(luigi.Event.BROKEN_TASK)(_on_failure)

"""The quiet console of ``surfacesplat``: stage start / finish lines, warnings and errors; Luigi's scheduling only
with ``--verbose``, everything in ``<workdir>/surfacesplat.log``; ``--help`` lists the tasks, ``--version``."""
from __future__ import annotations

import logging
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

import pipeline
from pipeline import errors
from stages import common

ROOT = Path(__file__).resolve().parent.parent


def surfacesplat(*args: str) -> subprocess.CompletedProcess:
    res = subprocess.run([sys.executable, "-m", "pipeline.cli", *args], cwd=ROOT, capture_output=True, timeout=300)
    res.stdout, res.stderr = res.stdout.decode(), res.stderr.decode()  # not text=True: keep "\r" as sent
    return res


def shown(res: subprocess.CompletedProcess) -> list[str]:
    """The lines a terminal shows (a progress bar cleared with "\\r" leaves nothing)."""
    lines = [line.split("\r")[-1] for line in (res.stdout + res.stderr).split("\n")]
    return [line for line in lines if line.strip()]


def test_a_run_shows_one_line_per_stage_start_and_finish_and_the_log_keeps_the_rest(tmp_path: Path) -> None:
    args = ("run", "PrepareScene", "--scene", "demo", "--config", "configs/tiny.yaml", "--workdir", str(tmp_path))
    res = surfacesplat(*args)
    assert res.returncode == 0, res.stderr[-3000:]
    lines = shown(res)
    assert len(lines) == 2, lines
    assert re.fullmatch(r"\d\d:\d\d:\d\d PrepareScene: started", lines[0])
    assert re.fullmatch(r"\d\d:\d\d:\d\d PrepareScene: done in \d+\.\d s", lines[1])
    log = errors.log_path(tmp_path).read_text()
    for text in ("Informed scheduler", "Luigi Execution Summary", "PrepareScene: computing in", "held out"):
        assert text in log, text
    verbose = surfacesplat(*args, "--verbose")  # nothing to do: Luigi says so, on the console too
    assert verbose.returncode == 0
    assert "Informed scheduler" in verbose.stderr and "complete ones were encountered" in verbose.stderr


def test_help_lists_every_task_with_one_line() -> None:
    res = surfacesplat("run", "--help")
    assert res.returncode == 0
    tasks = res.stdout.split("tasks:\n", 1)[1].splitlines()
    assert [line.split()[0] for line in tasks] == list(pipeline.__all__)
    assert "SurfaceSplatCycle  SurfaceSplat end to end" in res.stdout


def test_version() -> None:
    res = surfacesplat("--version")
    assert res.returncode == 0 and re.fullmatch(r"surfacesplat \S+\n", res.stdout)


def test_a_long_loop_logs_its_eta_once_on_the_console(monkeypatch: pytest.MonkeyPatch,
                                                       caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.setattr(common, "ETA_AFTER_S", 0.05)
    with caplog.at_level(logging.INFO, logger="stages"):
        for _ in common.track(range(40), 40, "toy loop", eta=True):
            time.sleep(0.01)
        for _ in common.track(range(40), 40, "quiet loop"):
            time.sleep(0.01)
    (record,) = caplog.records
    assert record.console and re.fullmatch(r"toy loop: ~\d+\.\d s left at \d+(\.\d)? it/s", record.getMessage())


def test_a_slow_loop_states_seconds_per_step(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.INFO, logger="stages"):
        common.log_eta("plane sweep", 1, 5, 36.0)
    assert caplog.records[0].getMessage() == "plane sweep: ~2 min 24 s left at 36 s/it"


def test_durations_read_well() -> None:
    assert [common.duration(s) for s in (4.24, 192, 3900)] == ["4.2 s", "3 min 12 s", "1 h 05 min"]

"""What every bench records beside its numbers: the commit it ran at (``+dirty`` when tracked files differ) and when."""
from __future__ import annotations

import subprocess
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def commit() -> str:
    """Short hash of HEAD, ``+dirty`` when tracked files differ from it ("unknown" outside a git checkout)."""
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True).stdout.strip()  # fmt: skip
    except OSError:
        return "unknown"
    return (out.stdout.strip() or "unknown") + ("+dirty" if dirty else "")


def stamp() -> dict[str, str]:
    """``{"commit": ..., "date": ...}`` for a results JSON."""
    return {"commit": commit(), "date": time.strftime("%Y-%m-%d %H:%M")}


def stamp_line(s: dict[str, str] | None = None) -> str:
    """The same (or a stamp taken earlier, e.g. before the bench wrote its files) as one Markdown line."""
    s = s or stamp()
    return f"Commit {s['commit']}, {s['date']}."

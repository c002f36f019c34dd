"""What every bench records beside its numbers: the commit it ran at (``+dirty`` when tracked files differ), when,
and the versions of the numeric packages (unpinned: a fresh bootstrap may install others, and the same commit then
trains a slightly different 3DGS)."""
from __future__ import annotations

import subprocess
import time
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("torch", "numpy", "scipy", "scikit-image", "open3d", "trimesh", "opencv-python-headless", "pycolmap")


def commit() -> str:
    """Short hash of HEAD, ``+dirty`` when tracked files differ from it ("unknown" outside a git checkout)."""
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True).stdout.strip()  # fmt: skip
    except OSError:
        return "unknown"
    return (out.stdout.strip() or "unknown") + ("+dirty" if dirty else "")


def packages() -> str:
    """``"torch 2.13.0+cpu, numpy ..."``: the installed versions of :data:`PACKAGES` (missing ones left out)."""
    found = []
    for name in PACKAGES:
        try:
            found.append(f"{name} {metadata.version(name)}")
        except metadata.PackageNotFoundError:
            continue
    return ", ".join(found)


def stamp() -> dict[str, str]:
    """``{"commit": ..., "date": ..., "packages": ...}`` for a results JSON."""
    return {"commit": commit(), "date": time.strftime("%Y-%m-%d %H:%M"), "packages": packages()}


def stamp_line(s: dict[str, str] | None = None) -> str:
    """The same (or a stamp taken earlier, e.g. before the bench wrote its files) as one Markdown line."""
    s = s or stamp()
    return f"Commit {s['commit']}, {s['date']}; {s.get('packages', 'packages not recorded')}."

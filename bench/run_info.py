"""What every bench records beside its numbers: the commit it ran at (``+dirty`` when tracked files other than the
benches' own results differ), when,
and the versions of torch and of the packages the bootstrap pins (another numeric stack trains slightly different
grids and Gaussians from the same commit)."""
from __future__ import annotations

import subprocess
import time
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONSTRAINTS = ROOT / "scripts" / "constraints.txt"  # the bootstrap's pins (``name==version`` lines)


def pinned_names() -> list[str]:
    """torch and the package names of :data:`CONSTRAINTS` (torch alone when the file is missing)."""
    lines = CONSTRAINTS.read_text().splitlines() if CONSTRAINTS.exists() else []
    return ["torch"] + [line.split("==")[0].strip() for line in lines if "==" in line and not line.startswith("#")]


def commit() -> str:
    """Short hash of HEAD, ``+dirty`` when tracked files differ from it ("unknown" outside a git checkout).

    Changes under ``bench/results/`` do not count: one bench's fresh table would otherwise mark the next bench of the
    same session dirty although the code it runs is HEAD's."""
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ".",
                                ":(exclude)bench/results"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    except OSError:
        return "unknown"
    return (out.stdout.strip() or "unknown") + ("+dirty" if dirty else "")


def packages() -> str:
    """``"torch 2.13.0+cpu, h5py ..."``: the installed versions of :func:`pinned_names` (missing ones left out)."""
    found = []
    for name in pinned_names():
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

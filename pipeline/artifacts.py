"""Content-addressed stage folders: signatures, partial folders, atomic completion, verified manifests, locks.

A stage's folder is ``<workdir>/<scene>/<stage>/<signature>/``; the signature hashes (stage name, stage code
version and fingerprint, the config sections the stage reads, upstream signatures; PrepareScene adds the source
fingerprint). Work happens in ``<signature>.partial/`` and is renamed into place with the manifest inside: a folder
without the ``.partial`` suffix was complete when written, and a killed run leaves only a partial folder that the
rerun resumes. The manifest lists every file of the folder with its size and SHA-256: a folder counts as complete
only while its files have the listed sizes (cheap, checked before a stage is used); ``verify`` checks the hashes.
A folder that fails is moved aside to ``<signature>.invalid-<time>/`` and recomputed.
"""
from __future__ import annotations

import fcntl
import hashlib
import json
import logging
import os
import platform
import shutil
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping

from stages.common import sha256_file

logger = logging.getLogger("pipeline")

MANIFEST = "manifest.json"


def signature(payload: Mapping[str, Any]) -> str:
    """Short stable hash of a JSON-serialisable payload."""
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


@dataclass(frozen=True)
class StageFolder:
    """Paths of one stage instance."""

    root: Path  # <workdir>/<scene>/<stage>/<signature>

    @property
    def partial(self) -> Path:
        return self.root.with_name(self.root.name + ".partial")

    @property
    def manifest(self) -> Path:
        return self.root / MANIFEST

    @property
    def lock_path(self) -> Path:
        """<workdir>/<scene>/.locks/<stage>.<signature>: kept out of the stage folders."""
        return self.root.parent.parent / ".locks" / f"{self.root.parent.name}.{self.root.name}"

    def is_complete(self) -> bool:
        """The manifest exists and every file it lists has its size (no file missing, none added)."""
        return self.manifest.exists() and not self.problems()

    def problems(self, hashes: bool = False) -> list[str]:
        """What is wrong with the complete folder: ``<file>: <why>`` per file (sizes; with ``hashes`` SHA-256 too)."""
        try:
            listed = {str(k): (int(v["size"]), str(v["sha256"])) for k, v in read_manifest(self.root)["files"].items()}
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
            return [f"{MANIFEST}: unreadable or without a file list ({type(e).__name__})"]
        present = set(list_files(self.root))
        out = [f"{name}: missing" for name in listed if name not in present]
        out += [f"{name}: not in the manifest" for name in sorted(present - set(listed))]
        for name, (size, digest) in listed.items():
            if name not in present:
                continue
            actual = (self.root / name).stat().st_size
            if actual != size:
                out.append(f"{name}: {actual} bytes, the manifest says {size}")
            elif hashes and sha256_file(self.root / name) != digest:
                out.append(f"{name}: content differs from the manifest (SHA-256)")
        return out

    def set_aside(self, problems: list[str]) -> Path:
        """Move a folder that failed its check to ``<signature>.invalid-<time>`` (kept for inspection)."""
        dest = self.root.with_name(f"{self.root.name}.invalid-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}")
        logger.warning("%s: failed its check (%s); moved to %s, recomputing", self.root, "; ".join(problems[:3]),
                       dest.name)  # fmt: skip
        os.replace(self.root, dest)
        return dest

    def begin(self) -> Path:
        """Create (or reuse, to resume) the partial folder."""
        self.partial.mkdir(parents=True, exist_ok=True)
        return self.partial

    def discard_partial(self) -> None:
        shutil.rmtree(self.partial, ignore_errors=True)

    def commit(self, manifest: Mapping[str, Any]) -> None:
        """List every file of the partial folder (size, SHA-256) in the manifest, write it and rename the folder
        into place (atomic on one file system)."""
        files = {name: {"size": (self.partial / name).stat().st_size, "sha256": sha256_file(self.partial / name)}
                 for name in list_files(self.partial)}  # fmt: skip
        tmp = self.partial / (MANIFEST + ".tmp")
        tmp.write_text(json.dumps({**manifest, "files": files}, indent=1, default=str))
        os.replace(tmp, self.partial / MANIFEST)
        if self.root.exists():  # a folder that failed its check must not block the rename
            shutil.rmtree(self.root)
        os.replace(self.partial, self.root)

    @contextmanager
    def locked(self) -> Iterator[None]:
        """Exclusive lock so that two workers never run the same stage instance at once."""
        with file_lock(self.lock_path):
            yield


@contextmanager
def file_lock(path: Path) -> Iterator[None]:
    """Exclusive advisory lock on ``path`` (created with its folder), held for the ``with`` block."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def list_files(folder: Path) -> list[str]:
    """Relative POSIX paths of every file under ``folder`` except the manifest (sorted)."""
    names = (p.relative_to(folder).as_posix() for p in Path(folder).rglob("*") if p.is_file())
    return sorted(n for n in names if n not in (MANIFEST, MANIFEST + ".tmp"))


def replace_folder(src: Path, dest: Path) -> None:
    """Put folder ``src`` in the place of ``dest`` (renames only: ``dest`` is never half-written)."""
    old = dest.with_name(f"{dest.name}.old-{os.getpid()}-{time.time_ns()}")
    if dest.exists():
        os.replace(dest, old)
    os.replace(src, dest)
    shutil.rmtree(old, ignore_errors=True)


def read_manifest(folder: Path) -> dict[str, Any]:
    return json.loads((Path(folder) / MANIFEST).read_text())


def sibling_lineages(folder: StageFolder) -> list[dict[str, str]]:
    """The ``lineage`` of every other complete folder of the same stage (unreadable manifests skipped)."""
    out = []
    for manifest in sorted(folder.root.parent.glob(f"*/{MANIFEST}")):
        if "." in manifest.parent.name or manifest.parent == folder.root:  # .partial / .invalid-* folders
            continue
        try:
            lineage = read_manifest(manifest.parent).get("lineage")
        except (OSError, ValueError, AttributeError):
            continue
        if isinstance(lineage, dict):
            out.append(lineage)
    return out


def environment() -> dict[str, str]:
    """Versions recorded in every manifest."""
    import numpy
    import torch

    import stages

    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": numpy.__version__,
        "surfacesplat": getattr(stages, "__version__", "0.1.0"),
        "host": platform.node(),
    }


def now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")

"""Content-addressed stage folders: signatures, partial folders, atomic completion and manifests.

A stage's folder is ``<workdir>/<scene>/<stage>/<signature>/``; the signature hashes (stage name, stage code
version, the config sections the stage reads, upstream signatures; PrepareScene adds the source fingerprint). Work
happens in ``<signature>.partial/`` and is renamed into place with the manifest inside: a folder without the
``.partial`` suffix is always complete, and a killed run leaves only a partial folder that the rerun resumes.
"""
from __future__ import annotations

import fcntl
import hashlib
import json
import os
import platform
import shutil
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping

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
        return self.manifest.exists()

    def begin(self) -> Path:
        """Create (or reuse, to resume) the partial folder."""
        self.partial.mkdir(parents=True, exist_ok=True)
        return self.partial

    def discard_partial(self) -> None:
        shutil.rmtree(self.partial, ignore_errors=True)

    def commit(self, manifest: Mapping[str, Any]) -> None:
        """Write the manifest into the partial folder and rename it into place (atomic on one file system)."""
        tmp = self.partial / (MANIFEST + ".tmp")
        tmp.write_text(json.dumps(manifest, indent=1, default=str))
        os.replace(tmp, self.partial / MANIFEST)
        if self.root.exists():  # a stale incomplete folder (never produced by us) must not block the rename
            shutil.rmtree(self.root)
        os.replace(self.partial, self.root)

    @contextmanager
    def locked(self) -> Iterator[None]:
        """Exclusive lock so that two workers never run the same stage instance at once."""
        self.lock_path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.lock_path, "w") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)


def read_manifest(folder: Path) -> dict[str, Any]:
    return json.loads((Path(folder) / MANIFEST).read_text())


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

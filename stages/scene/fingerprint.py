"""Source fingerprint: a hash of every byte of every file a scene folder holds, for cache signatures.

Every file under the folder (symbolic links followed, names starting with ``.`` skipped) is hashed in full with
SHA-256, streamed in chunks. A loader reads only such files (``stages.scene.source.inside_folder``), so the
fingerprint covers everything a scene reads. Per-file digests are cached in a small JSON file keyed by path, size,
mtime and ctime, so an identical rerun hashes nothing; a file modified less than ``RACY_SECONDS`` before it was
hashed is not cached (its timestamp cannot yet tell a later edit apart).
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path
from typing import Iterator, Optional

from stages.common import InputError, config_to_dict, sha256_file
from stages.scene.config import DEMO_VERSION, DemoSceneConfig, SceneConfig

DEMO = "demo"
RACY_SECONDS = 2.0  # files modified this recently are hashed again next time (coarse file-system timestamps)


def scene_files(folder: Path) -> Iterator[Path]:
    """Every regular file under ``folder`` except hidden ones, sorted, following symbolic links (each folder once)."""
    seen: set[str] = set()
    for root, dirs, files in os.walk(folder, followlinks=True):
        real = os.path.realpath(root)
        if real in seen:  # a link cycle, or two links to one folder
            dirs[:] = []
            continue
        seen.add(real)
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        for name in sorted(files):
            path = Path(root) / name
            if not name.startswith(".") and path.is_file():
                yield path


class DigestCache:
    """SHA-256 digests of files, remembered by (path, size, mtime_ns, ctime_ns) in a JSON file (or not at all)."""

    def __init__(self, path: Optional[Path]):
        self.path = Path(path) if path is not None else None
        self.entries: dict[str, list] = {}  # absolute path -> [size, mtime_ns, ctime_ns, sha256]
        self.used: set[str] = set()  # keys asked for since loading
        self.changed = False
        if self.path is not None and self.path.is_file():
            try:
                self.entries = dict(json.loads(self.path.read_text()))
            except (ValueError, TypeError):  # a damaged cache is only a slower run
                self.entries = {}

    def digest(self, path: Path) -> str:
        st = path.stat()
        key, stamp = str(path.absolute()), [st.st_size, st.st_mtime_ns, st.st_ctime_ns]
        self.used.add(key)
        entry = self.entries.get(key)
        if isinstance(entry, list) and len(entry) == 4 and entry[:3] == stamp:
            return str(entry[3])
        digest = sha256_file(path)
        if time.time_ns() - max(st.st_mtime_ns, st.st_ctime_ns) > RACY_SECONDS * 1e9:
            self.entries[key] = [*stamp, digest]
            self.changed = True
        return digest

    def forget_unused(self, folder: Path) -> None:
        """Drop the entries under ``folder`` that :meth:`digest` was not asked for (deleted or renamed files)."""
        prefix = str(folder.absolute()) + os.sep
        gone = [k for k in self.entries if k.startswith(prefix) and k not in self.used]
        for key in gone:
            del self.entries[key]
        self.changed |= bool(gone)

    def save(self) -> None:
        """Write the cache atomically (a unique temporary file, then a rename: concurrent runs never mix)."""
        if self.path is None or not self.changed:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f"{self.path.name}.{os.getpid()}.{time.time_ns()}.tmp")
        tmp.write_text(json.dumps(self.entries))
        os.replace(tmp, self.path)


def fingerprint_source(source: str | Path, cfg: SceneConfig, demo_cfg: DemoSceneConfig,
                       cache: Optional[Path] = None) -> str:
    """Content fingerprint of a source (16 hex digits) for cache signatures.

    Args:
        source: ``demo`` or a scene folder.
        cfg: scene settings (the chosen format is part of the fingerprint).
        demo_cfg: generator settings (the demo's fingerprint is these and the generator version).
        cache: JSON file of per-file digests (None: hash every file).
    """
    h = hashlib.sha256()
    if str(source) == DEMO:
        h.update(json.dumps({"demo": config_to_dict(demo_cfg), "version": DEMO_VERSION}, sort_keys=True).encode())
        return h.hexdigest()[:16]
    folder = Path(source)
    if not folder.is_dir():
        raise InputError(folder, "scene folder does not exist")
    h.update(cfg.format.encode())
    digests = DigestCache(cache)
    for path in scene_files(folder):
        h.update(f"{path.relative_to(folder).as_posix()}\0{digests.digest(path)}\0".encode())
    digests.forget_unused(folder)
    digests.save()
    return h.hexdigest()[:16]

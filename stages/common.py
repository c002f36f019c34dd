"""Small utilities shared by every stage: progress reporting, step schedules, devices, input and write errors, image
writing, file hashes, checkpoints."""
from __future__ import annotations

import hashlib
import math
import sys
import time
from dataclasses import asdict, fields, is_dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable, Iterator, Optional, Sequence, TypeVar

if TYPE_CHECKING:
    import torch

from tqdm.auto import tqdm

from stages import logger

T = TypeVar("T")

CHUNK = 1 << 20  # bytes read at a time when hashing a file

# A stage reports progress as (fraction done in [0, 1], short status message).
ProgressFn = Callable[[float, str], None]

# ``extra=`` of the INFO records a quiet console shows (stage start / finish, ETA); every other INFO record goes to
# the log file only (``pipeline.cli``).
CONSOLE = {"console": True}


def no_progress(fraction: float, message: str) -> None:
    """Progress callback that ignores everything (default for library use)."""


class InputError(ValueError):
    """Bad input: the message names the offending file and what is wrong with it."""

    def __init__(self, path: Any, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class WriteError(OSError):
    """A file could not be written (disk full, read-only folder, ...): the message names the file."""

    def __init__(self, path: Any, problem: str = "could not be written (disk full or read-only?)"):
        self.path = str(path)
        super().__init__(f"{self.path}: {problem}")


def write_image(path: Any, image: Any, params: Sequence[int] = ()) -> None:
    """``cv2.imwrite`` (format from the suffix, ``params`` such as ``(cv2.IMWRITE_JPEG_QUALITY, 95)``) that raises
    ``WriteError`` naming the file when OpenCV could not write it."""
    import cv2

    try:
        ok = cv2.imwrite(str(path), image, list(params))
    except cv2.error as e:
        raise WriteError(path, f"could not be written ({' '.join(str(e).split())})") from e
    if not ok:
        raise WriteError(path)


ETA_AFTER_S = 10.0  # a loop with ``eta`` logs its estimate once it has run this long (past its first step)


def duration(seconds: float) -> str:
    """``4.2 s``, ``3 min 12 s``, ``1 h 05 min``."""
    if seconds < 60:
        return f"{seconds:.1f} s"
    minutes, secs = divmod(int(round(seconds)), 60)
    if minutes < 60:
        return f"{minutes} min {secs:02d} s"
    return f"{minutes // 60} h {minutes % 60:02d} min"


def log_eta(desc: str, done: int, total: int, seconds: float) -> None:
    """One console line: ``coarse SDF: ~3 min 52 s left at 12 it/s`` (``done`` steps took ``seconds``); a loop
    slower than a step a second reads ``plane sweep: ~1 min 48 s left at 36 s/it``."""
    rate = done / max(seconds, 1e-9)
    speed = (f"{rate:.1f} it/s" if rate < 10 else f"{rate:.0f} it/s") if rate >= 1 else f"{1 / rate:.0f} s/it"
    with tqdm.external_write_mode(file=sys.stderr):  # clear the bars, write the line, redraw them
        logger.info("%s: ~%s left at %s", desc, duration((total - done) / rate), speed, extra=CONSOLE)


def track(
    iterable: Iterable[T],
    total: int,
    desc: str,
    progress: Optional[ProgressFn] = None,
    every: int = 1,
    postfix: Optional[Callable[[], str]] = None,
    eta: bool = False,
) -> Iterator[T]:
    """Iterate with a tqdm bar and feed the same fraction to ``progress`` every ``every`` steps.

    Args:
        iterable: what to iterate over.
        total: number of items (for the fraction).
        desc: bar description, also the status message prefix.
        progress: stage progress callback (Luigi's percentage / status message).
        every: callback period in items.
        postfix: optional function returning a short string (e.g. current loss) for the message.
        eta: log the time left once, from the throughput after the first step, when the loop runs ``ETA_AFTER_S``.
    """
    # In a log file (no TTY) a bar line every second would flood it: update every 30 s there.
    interval = 1.0 if sys.stderr.isatty() else 30.0
    bar = tqdm(iterable, total=total, desc=desc, leave=False, dynamic_ncols=True, mininterval=interval)
    first: Optional[float] = None  # when the first step ended (it warms up: not counted)
    try:
        for i, item in enumerate(bar):
            yield item
            if eta:
                now = time.perf_counter()
                if first is None:
                    first = now
                elif now - first > ETA_AFTER_S and i + 1 < total:
                    log_eta(desc, i, total - 1, now - first)
                    eta = False
            if progress is not None and ((i + 1) % every == 0 or i + 1 == total):
                msg = f"{desc} {i + 1}/{total}"
                if postfix is not None:
                    extra = postfix()
                    msg += f" {extra}"
                    bar.set_postfix_str(extra, refresh=False)
                progress((i + 1) / max(total, 1), msg)
    finally:  # also when the loop stops on an error: clear the bar before the error is printed
        bar.close()


# Auto cadence (log_every / checkpoint_every = 0): about this many log.csv rows and checkpoints per run.
LOG_ROWS_PER_RUN = 100
CHECKPOINTS_PER_RUN = 5


def steps_of(fraction: float, iterations: int) -> int:
    """Step count of ``fraction`` of a run of ``iterations`` steps: rounded half up, at least 1."""
    return max(int(math.floor(fraction * iterations + 0.5)), 1)


def every_or_auto(every: int, iterations: int, per_run: int) -> int:
    """A period in steps: ``every`` when > 0, else (0 = auto) the period giving about ``per_run`` events a run."""
    return every if every > 0 else steps_of(1.0 / per_run, iterations)


def resolve_device(name: str = "auto") -> "torch.device":
    """``auto`` picks CUDA when available, else CPU; anything else is passed to ``torch.device``."""
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def config_from_dict(cls: type[T], values: dict[str, Any]) -> T:
    """Build a (flat) dataclass config from a dict; unknown keys raise ``KeyError``."""
    names = {f.name for f in fields(cls)}  # type: ignore[arg-type]
    unknown = set(values) - names
    if unknown:
        raise KeyError(f"unknown keys for {cls.__name__}: {sorted(unknown)}")
    kwargs = {}
    for f in fields(cls):  # type: ignore[arg-type]
        if f.name in values:
            v = values[f.name]
            if isinstance(f.default, float) and isinstance(v, str):  # YAML 1.1 reads 1e-6 (no dot) as a string
                try:
                    v = float(v)
                except ValueError:
                    raise KeyError(f"{cls.__name__}.{f.name}: expected a number, got {v!r}") from None
            kwargs[f.name] = tuple(v) if isinstance(v, list) else v
    return cls(**kwargs)


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Plain-JSON dict of a dataclass config (tuples become lists)."""
    assert is_dataclass(cfg)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(cfg).items()}


def sha256_file(path: Path) -> str:
    """Hex SHA-256 of every byte of a file, read in chunks of ``CHUNK`` bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(CHUNK):
            h.update(chunk)
    return h.hexdigest()


def read_checkpoint(path: Path, map_location: Any, companions: Sequence[Path] = ()) -> Optional[dict[str, Any]]:
    """The checkpoint at ``path`` (tensors, dicts, lists and numbers only), or None when there is none.

    A checkpoint that cannot be read (zero bytes, random bytes, truncated) is named in a warning and deleted together
    with ``companions`` (checkpoints that only make sense with it), so that the stage restarts from scratch instead
    of failing on every rerun.
    """
    import torch

    path = Path(path)
    if not path.exists():
        return None
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # any failure to read it: the file is corrupt
        logger.warning("%s: corrupt checkpoint (%s: %s); deleted, the stage restarts from scratch", path,
                       type(e).__name__, str(e).splitlines()[0] if str(e) else "")
        for p in (path, *companions):
            Path(p).unlink(missing_ok=True)
        return None

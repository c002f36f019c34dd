"""``surfacesplat`` command line: run a workflow, show the cache state of every stage, verify the artifacts' hashes,
run a batch of scenes.

    surfacesplat run SurfaceSplatCycle --scene demo --config configs/demo.yaml [--set key=value ...] [--workers N]
    surfacesplat status --scene demo --config configs/demo.yaml [--task SurfaceSplatCycle]
    surfacesplat verify --scene demo --config configs/demo.yaml [--task SurfaceSplatCycle]
    surfacesplat batch scenes.yaml --workers 2
    surfacesplat export --scene demo --config configs/demo.yaml --out exported/ [--decimate 50000]

Exit codes: 0 success, 1 a stage failed (``verify``: an artifact failed its check), 2 bad input or configuration.
The console shows one line per stage start and finish, progress bars, warnings and errors; everything else (Luigi's
scheduling, each stage's own INFO lines) goes to ``<workdir>/surfacesplat.log``, and with ``--verbose`` to the
console too.
"""
from __future__ import annotations

import argparse
import importlib.metadata
import inspect
import logging
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import luigi
from luigi.execution_summary import LuigiStatusCode

import pipeline
from pipeline import errors
from pipeline.base import DEFAULT_WORKDIR, StageTask
from pipeline.config import load_config

logger = logging.getLogger("pipeline")

FAILED = {LuigiStatusCode.FAILED, LuigiStatusCode.FAILED_AND_SCHEDULING_FAILED, LuigiStatusCode.SCHEDULING_FAILED,
          LuigiStatusCode.NOT_RUN, LuigiStatusCode.MISSING_EXT}


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scene", required=True, help="built-in scene name ('demo') or a scene folder")
    p.add_argument("--config", action="append", default=[], help="YAML merged over configs/default.yaml (repeatable)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)")
    p.add_argument("--workdir", default=DEFAULT_WORKDIR, help="artifact root (default ./workdir)")


def _scheduler(p: argparse.ArgumentParser) -> None:
    p.add_argument("--workers", type=int, default=1, help="parallel Luigi workers")
    p.add_argument("--scheduler-host", default=None, help="central luigid host (default: local scheduler)")
    p.add_argument("--scheduler-port", type=int, default=8082, help="central luigid port")
    p.add_argument("--verbose", action="store_true",
                   help="also print Luigi's scheduling, every INFO line and the traceback of a bad input or config")


def _mesh_formats(value: str) -> tuple[str, ...]:
    from stages.export.mesh import MESH_FORMATS

    formats = tuple(f.strip() for f in value.split(",") if f.strip())
    unknown = sorted(set(formats) - set(MESH_FORMATS))
    if unknown or not formats:
        raise argparse.ArgumentTypeError(f"unknown mesh format(s) {unknown}; choose from {', '.join(MESH_FORMATS)}")
    return formats


def version() -> str:
    """The installed package's version (``unknown`` when the checkout is used without installing it)."""
    try:
        return importlib.metadata.version("surfacesplat")
    except importlib.metadata.PackageNotFoundError:
        return "unknown (not installed)"


def task_list() -> str:
    """``tasks:`` and one line per task of ``pipeline``: its name and the first line of its docstring."""
    tasks = {name: getattr(pipeline, name) for name in pipeline.__all__}
    width = max(map(len, tasks))
    lines = [f"  {name:<{width}}  {(inspect.getdoc(cls) or '').splitlines()[0]}" for name, cls in tasks.items()]
    return "tasks:\n" + "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="surfacesplat", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"%(prog)s {version()}")
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run a workflow task (SurfaceSplatCycle, SDFOnly, Ablation, NeuSG, ...)",
                         epilog=task_list(), formatter_class=argparse.RawDescriptionHelpFormatter)
    run.add_argument("task", help="task name, e.g. SurfaceSplatCycle")
    _common(run)
    _scheduler(run)
    run.add_argument("--cycles", type=int, default=None, help="SurfaceSplatCycle: number of cycles")
    for name, text in (("status", "list every stage of a workflow with its signature and cache state"),
                       ("verify", "check the SHA-256 of every file of every computed stage of a workflow")):
        inspect = sub.add_parser(name, help=text)
        inspect.add_argument("--task", default="SurfaceSplatCycle", help="workflow task to inspect")
        _common(inspect)
        inspect.add_argument("--cycles", type=int, default=None, help="SurfaceSplatCycle: number of cycles")
    export = sub.add_parser("export", help="run what is missing, then export mesh, splats and cameras (world frame)")
    export.add_argument("--task", default="SurfaceSplatCycle", help="workflow whose result is exported")
    _common(export)
    _scheduler(export)
    export.add_argument("--cycles", type=int, default=None, help="SurfaceSplatCycle: number of cycles")
    export.add_argument("--out", required=True, help="folder receiving the exported files")
    export.add_argument("--decimate", type=int, default=None, metavar="N", help="decimate the mesh to about N faces")
    export.add_argument("--mesh-formats", type=_mesh_formats, default="ply,obj,glb",
                        help="comma-separated mesh formats (ply, obj, glb)")
    export.add_argument("--no-colors", action="store_true", help="no per-vertex colours from the SDF colour net")
    batch = sub.add_parser("batch", help="run one workflow over the scenes of a YAML file")
    batch.add_argument("scenes_file", help="YAML list of {scene, task, config, set}")
    batch.add_argument("--workdir", default=DEFAULT_WORKDIR, help="artifact root (default ./workdir)")
    _scheduler(batch)
    return parser


def make_task(name: str, args: argparse.Namespace) -> luigi.Task:
    cls = getattr(pipeline, name, None)
    if cls is None or not isinstance(cls, type) or not issubclass(cls, luigi.Task):
        raise SystemExit(f"surfacesplat: unknown task {name!r}; choose from {', '.join(pipeline.__all__)}")
    params: dict[str, Any] = dict(scene=args.scene, config=",".join(args.config), set=" ".join(args.set),
                                  workdir=args.workdir)
    if getattr(args, "cycles", None) is not None and "cycles" in dict(cls.get_params()):
        params["cycles"] = args.cycles
    load_config(params["config"], params["set"])  # fail early, with the config error, before Luigi starts
    return cls(**params)


def export(task: luigi.Task, args: argparse.Namespace) -> int:
    """Run ``task`` (what is missing), then write its result in the world frame to ``args.out``."""
    from stages.export.run import ExportConfig, run_export

    if getattr(task, "export_inputs", lambda: None)() is None:
        print(f"surfacesplat: error: {type(task).__name__} has no result to export; use SurfaceSplatCycle",
              file=sys.stderr)  # fmt: skip
        return 2
    code = run_tasks([task], args)
    if code != 0:
        return code
    cfg = ExportConfig(mesh_formats=args.mesh_formats, decimate=args.decimate, colors=not args.no_colors)
    result = run_export(task.export_inputs(), cfg, Path(args.out), device=task.device)
    print(f"\nExported {len(result.files)} files to {Path(args.out).resolve()}")
    return 0


def walk(task: luigi.Task) -> Iterator[luigi.Task]:
    """Every task of the graph below ``task`` (dependencies first, each once)."""
    seen: set[str] = set()

    def visit(t: luigi.Task) -> Iterator[luigi.Task]:
        if t.task_id in seen:
            return
        seen.add(t.task_id)
        for dep in luigi.task.flatten(t.requires()):
            yield from visit(dep)
        yield t

    yield from visit(task)


def stage_rows(task: luigi.Task) -> list[tuple[str, StageTask]]:
    """(label, task) of every distinct stage folder of the workflow, dependencies first."""
    rows: dict[str, tuple[str, StageTask]] = {}
    for t in walk(task):
        if isinstance(t, StageTask):
            rows.setdefault(str(t.folder.root), (t.label, t))
    return list(rows.values())


def print_status(task: luigi.Task) -> None:
    rows = [(label, t.signature, t.cache_state(), str(t.folder.root)) for label, t in stage_rows(task)]
    width = max(len(r[0]) for r in rows)
    for label, sig, state, path in rows:
        print(f"{label:<{width}}  {sig}  {state:<14} {path}")


def verify(task: luigi.Task) -> int:
    """Print ok / FAILED (with each problem) / missing per stage; 1 when any computed stage fails, else 0."""
    rows = stage_rows(task)
    width = max(len(label) for label, _ in rows)
    failed = 0
    for label, t in rows:
        if not t.folder.manifest.exists():
            print(f"{label:<{width}}  missing  {t.folder.root}")
            continue
        problems = t.folder.problems(hashes=True)
        failed += bool(problems)
        print(f"{label:<{width}}  {'FAILED' if problems else 'ok':<7}  {t.folder.root}")
        for problem in problems:
            print(f"{'':<{width}}    {problem}")
    print(f"{len(rows)} stages, {failed} failed")
    return 1 if failed else 0


def run_tasks(tasks: list[luigi.Task], args: argparse.Namespace) -> int:
    env: dict[str, Any] = {"workers": args.workers, "log_level": "INFO"}  # Luigi's default DEBUG floods the log
    if args.scheduler_host:
        env.update(scheduler_host=args.scheduler_host, scheduler_port=args.scheduler_port)
    else:
        env["local_scheduler"] = True
    # Luigi's own console handler would print its scheduling: ``quiet_console`` routes its logger instead.
    luigi.configuration.get_config().set("core", "no_configure_logging", "true")
    result = luigi.build(tasks, detailed_summary=True, **env)  # Luigi logs its execution summary itself
    if errors.reported():  # a bad input found while Luigi scheduled or ran a stage (printed as one line)
        return 2
    if result.status in FAILED:
        print(f"surfacesplat: {result.status.value[1]} (see {errors.log_path(getattr(tasks[0], 'workdir', '.'))})",
              file=sys.stderr)
        return 1
    return 0


class ConsoleFilter(logging.Filter):
    """Passes warnings, errors and the records marked ``extra=CONSOLE`` (stage start / finish); everything when
    verbose."""

    def __init__(self, verbose: bool):
        super().__init__()
        self.verbose = verbose

    def filter(self, record: logging.LogRecord) -> bool:
        return self.verbose or record.levelno >= logging.WARNING or bool(getattr(record, "console", False))


class ConsoleFormatter(logging.Formatter):
    """``12:03:41 CoarseSDF: started``; warnings and errors say which they are."""

    def __init__(self) -> None:
        super().__init__("%(asctime)s %(message)s", datefmt="%H:%M:%S")

    def formatMessage(self, record: logging.LogRecord) -> str:
        text = super().formatMessage(record)
        return text if record.levelno < logging.WARNING else text.replace(" ", f" {record.levelname}: ", 1)


@contextmanager
def quiet_console(workdir: str | Path, verbose: bool) -> Iterator[None]:
    """Log everything of ``pipeline``, ``stages`` and Luigi to ``<workdir>/surfacesplat.log``; show on the console
    only what ``ConsoleFilter`` passes."""
    log_file = errors.log_path(workdir)
    log_file.parent.mkdir(parents=True, exist_ok=True)
    console = logging.StreamHandler()
    console.setFormatter(ConsoleFormatter())
    console.addFilter(ConsoleFilter(verbose))
    to_file = logging.FileHandler(log_file)
    to_file.setFormatter(logging.Formatter("%(asctime)s %(process)d %(name)s %(levelname)s %(message)s"))
    handlers = [(name, h) for name in ("pipeline", "stages", "luigi-interface") for h in (console, to_file)]
    for name, h in handlers:
        logging.getLogger(name).addHandler(h)
        logging.getLogger(name).setLevel(logging.INFO)
    try:
        yield
    finally:
        for name, h in handlers:
            logging.getLogger(name).removeHandler(h)
        to_file.close()


def main(argv: list[str] | None = None) -> int:
    """Exit codes: 0 done, 1 a stage failed, 2 bad input or config (one line on stderr, traceback in the log)."""
    args = build_parser().parse_args(argv)
    errors.reset()
    verbose = bool(getattr(args, "verbose", False))
    errors.set_verbose(verbose)
    with quiet_console(args.workdir, verbose):
        try:
            return _main(args)
        except errors.BAD_INPUT as e:
            errors.report(e, args.workdir)
            return 2


def _main(args: argparse.Namespace) -> int:
    if args.command == "batch":
        task = pipeline.Batch(scenes_file=args.scenes_file, workdir=args.workdir)
        return run_tasks([task], args)
    task = make_task(args.task, args)
    if isinstance(task, StageTask):
        task.check_inputs()  # config, scene and view selection: one line and exit 2 before Luigi starts
    if args.command == "status":
        print_status(task)
        return 0
    if args.command == "verify":
        return verify(task)
    if args.command == "export":
        return export(task, args)
    code = run_tasks([task], args)
    if code == 0 and isinstance(task, pipeline.SurfaceSplatCycle):
        report = Path(task.result_dir) / "report" / "index.html"
        print(f"\nResult: {task.result_dir}\nReport: {report.resolve()}")
    return code


if __name__ == "__main__":
    sys.exit(main())

"""``surfacesplat`` command line: run a workflow, show the cache status of every stage, run a batch of scenes.

    surfacesplat run SurfaceSplatCycle --scene demo --config configs/demo.yaml [--set key=value ...] [--workers N]
    surfacesplat status --scene demo --config configs/demo.yaml [--task SurfaceSplatCycle]
    surfacesplat batch scenes.yaml --workers 2
"""
from __future__ import annotations

import argparse
import logging
import sys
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
    p.add_argument("--verbose", action="store_true", help="also print the traceback of a bad input or config")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="surfacesplat", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run a workflow task (SurfaceSplatCycle, SDFOnly, Ablation, NeuSG, ...)")
    run.add_argument("task", help="task name, e.g. SurfaceSplatCycle")
    _common(run)
    _scheduler(run)
    run.add_argument("--cycles", type=int, default=None, help="SurfaceSplatCycle: number of cycles")
    status = sub.add_parser("status", help="list every stage of a workflow with its signature and cache state")
    status.add_argument("--task", default="SurfaceSplatCycle", help="workflow task to inspect")
    _common(status)
    status.add_argument("--cycles", type=int, default=None, help="SurfaceSplatCycle: number of cycles")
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


def print_status(task: luigi.Task) -> None:
    rows = []
    for t in walk(task):
        if not isinstance(t, StageTask):
            continue
        state = "cached" if t.folder.is_complete() else ("partial" if t.folder.partial.exists() else "missing")
        label = type(t).__name__ + (f"[cycle {t.cycle}]" if hasattr(t, "cycle") else "")
        rows.append((label, t.signature, state, str(t.folder.root)))
    unique = list(dict.fromkeys(rows))
    width = max(len(r[0]) for r in unique)
    for label, sig, state, path in unique:
        print(f"{label:<{width}}  {sig}  {state:<8} {path}")


def run_tasks(tasks: list[luigi.Task], args: argparse.Namespace) -> int:
    env: dict[str, Any] = {"workers": args.workers, "log_level": "INFO"}  # Luigi's default DEBUG floods the console
    if args.scheduler_host:
        env.update(scheduler_host=args.scheduler_host, scheduler_port=args.scheduler_port)
    else:
        env["local_scheduler"] = True
    result = luigi.build(tasks, detailed_summary=True, **env)  # Luigi logs its execution summary itself
    if errors.reported():  # a bad input found while Luigi scheduled or ran a stage (printed as one line)
        return 2
    return 1 if result.status in FAILED else 0


def main(argv: list[str] | None = None) -> int:
    """Exit codes: 0 done, 1 a stage failed, 2 bad input or config (one line on stderr, traceback in the log)."""
    args = build_parser().parse_args(argv)
    errors.reset()
    errors.set_verbose(bool(getattr(args, "verbose", False)))
    log_file = errors.log_path(args.workdir)
    log_file.parent.mkdir(parents=True, exist_ok=True)
    console = logging.StreamHandler()
    console.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s %(message)s"))
    to_file = logging.FileHandler(log_file)
    to_file.setFormatter(logging.Formatter("%(asctime)s %(process)d %(name)s %(levelname)s %(message)s"))
    handlers = [(name, h) for name in ("pipeline", "stages") for h in (console, to_file)]
    handlers.append(("luigi-interface", to_file))
    for name, h in handlers:  # Luigi configures its own console handler of 'luigi-interface'
        logging.getLogger(name).addHandler(h)
        logging.getLogger(name).setLevel(logging.INFO)
    try:
        return _main(args)
    except errors.BAD_INPUT as e:
        errors.report(e, args.workdir)
        return 2
    finally:
        for name, h in handlers:
            logging.getLogger(name).removeHandler(h)
        to_file.close()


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
    code = run_tasks([task], args)
    if code == 0 and isinstance(task, pipeline.SurfaceSplatCycle):
        report = Path(task.result_dir) / "report" / "index.html"
        print(f"\nResult: {task.result_dir}\nReport: {report.resolve()}")
    return code


if __name__ == "__main__":
    sys.exit(main())

"""Code fingerprints: a hash of the source a stage runs, so that editing a stage's code re-runs it (and only it and
its dependants).

A task's code is the source of its class (and of the classes it inherits from, up to ``StageTask``), the module-level
functions of its module that the class calls, and every project module (``stages.*``, ``pipeline.*``) these import,
followed transitively through the imports of those modules (static, from the AST: imports inside functions count).
Computed once per process per class.
"""
from __future__ import annotations

import ast
import functools
import hashlib
import inspect
import sys
import textwrap
from pathlib import Path
from typing import Iterable

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("stages", "pipeline")


def module_file(name: str) -> Path | None:
    """Source file of a project module name (``stages.sdf.grid`` -> stages/sdf/grid.py), or None."""
    if name.split(".")[0] not in PACKAGES:
        return None
    base = ROOT.joinpath(*name.split("."))
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    return None


def imported_modules(tree: ast.AST, current: str) -> set[str]:
    """Project modules imported anywhere in ``tree`` (``current``: the module's name, for relative imports)."""
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = current.split(".")[: -node.level]
                base = ".".join([*pkg, base] if base else pkg)
            names = [base] + [f"{base}.{a.name}" for a in node.names]  # `from pkg import module` names a module
        else:
            continue
        for name in names:
            parts = name.split(".")
            for i in range(1, len(parts) + 1):  # importing a.b.c runs a/__init__, a/b/__init__ too
                prefix = ".".join(parts[:i])
                if module_file(prefix) is not None:
                    out.add(prefix)
    return out


@functools.lru_cache(maxsize=None)
def _module_closure(name: str) -> frozenset[str]:
    seen: set[str] = set()
    todo = [name]
    while todo:
        mod = todo.pop()
        if mod in seen:
            continue
        seen.add(mod)
        path = module_file(mod)
        if path is not None:
            todo += imported_modules(ast.parse(path.read_text()), mod) - seen
    return frozenset(seen)


def modules_closure(names: Iterable[str]) -> set[str]:
    """The project modules ``names`` and everything they import, transitively."""
    out: set[str] = set()
    for name in names:
        out |= _module_closure(name)
    return out


def _class_sources(cls: type, stop: type) -> list[str]:
    """Source text of ``cls`` and of its bases below ``stop`` (project classes only)."""
    sources = []
    for klass in cls.__mro__:
        if klass is stop or not issubclass(klass, stop) or klass.__module__.split(".")[0] not in PACKAGES:
            continue
        sources.append(textwrap.dedent(inspect.getsource(klass)))
    return sources


@functools.lru_cache(maxsize=None)
def code_fingerprint(cls: type, stop: type) -> str:
    """Hash of the code run by task class ``cls`` (see the module docstring); ``stop``: the base not included."""
    texts = _class_sources(cls, stop)
    modules: set[str] = set()
    for klass in cls.__mro__:
        if klass is stop or not issubclass(klass, stop):
            continue
        module = sys.modules[klass.__module__]
        tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        called = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)}
        for name in sorted(called):
            fn = getattr(module, name, None)
            if inspect.isfunction(fn) and fn.__module__ == module.__name__:
                src = textwrap.dedent(inspect.getsource(fn))
                texts.append(src)
                tree = ast.Module(body=[*tree.body, *ast.parse(src).body], type_ignores=[])
        modules |= imported_modules(tree, module.__name__)
    h = hashlib.sha256()
    for text in texts:
        h.update(text.encode())
    for name in sorted(modules_closure(modules)):
        path = module_file(name)
        h.update(name.encode() + b"\0" + path.read_bytes() + b"\0")  # type: ignore[union-attr]
    return h.hexdigest()[:16]

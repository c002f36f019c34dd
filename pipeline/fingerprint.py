"""Code fingerprints: a hash of the source a stage runs, so that editing a stage's code re-runs it (and only it and
its dependants).

A task's code is the source of its class (and of the classes it inherits from, up to ``StageTask``), the project
functions the class refers to by name, and every ``stages`` module these import, followed transitively through the
imports of those modules (static, from the AST: imports inside functions count). What is hashed is the source as
the interpreter reads it (:func:`code_text`): comments, docstrings and layout are left out, so editing them re-runs
nothing. A task whose configuration leaves one of those functions uncalled names it in ``code_skip`` (FineSDF without
NeuSG's constraints never runs the joint optimisation), so that editing it re-runs only the tasks that call it.
Computed once per process per class and ``code_skip``.
"""
from __future__ import annotations

import ast
import functools
import hashlib
import inspect
import re
import sys
import textwrap
from pathlib import Path
from typing import Iterable

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("stages", "pipeline")  # project packages: their functions called by a task class are part of its code
FOLLOWED = ("stages",)  # packages whose imports are followed (pipeline's task modules import every stage lazily)


@functools.lru_cache(maxsize=None)
def code_text(source: str) -> str:
    """``source`` without its comments, docstrings and layout: the parsed tree written back (``ast.unparse``).

    Two sources that differ only in those give the same text; any change to a statement, a name or a constant
    changes it. Text that does not parse is returned as it is (the import fails at run time anyway).
    """
    try:
        tree = ast.parse(source)
    except SyntaxError:
        return source
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(getattr(first.value, "value", None), str):  # a docstring
                node.body = node.body[1:] or [ast.Pass()]
    return ast.unparse(tree)


def module_file(name: str) -> Path | None:
    """Source file of a project module name (``stages.sdf.grid`` -> stages/sdf/grid.py), or None."""
    if name.split(".")[0] not in FOLLOWED:
        return None
    base = ROOT.joinpath(*name.split("."))
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    return None


# `import a.b as c, d` or `from .a import (b, c)` at the start of a line (in functions too; docstrings may add
# harmless extra names): a regular expression is ~50x faster than walking the AST of every module.
_IMPORT = re.compile(r"^[ \t]*(?:from[ \t]+(\.*[\w.]*)[ \t]+import[ \t]+(\([^)]*\)|[^\n#]*)|import[ \t]+([^\n#]*))", re.M)


def imported_modules(source: str, current: str) -> set[str]:
    """Project modules imported anywhere in ``source`` (``current``: the module's name, for relative imports).

    ``import a.b`` and ``from a.b import c`` name ``a.b`` (or the submodule ``a.b.c`` when ``c`` is one), not the
    packages above it: a package's ``__init__`` counts only when it is what is imported from.
    """
    out: set[str] = set()
    for base, names, plain in _IMPORT.findall(source):
        if plain:
            candidates = [part.split()[0] for part in plain.split(",") if part.strip()]
        else:
            level = len(base) - len(base.lstrip("."))
            base = base.lstrip(".")
            if level:
                pkg = current.split(".")[:-level]
                base = ".".join([*pkg, base] if base else pkg)
            items = [part.split()[0] for part in names.strip("() \n").replace("\n", " ").split(",") if part.strip()]
            subs = [f"{base}.{item}" for item in items if module_file(f"{base}.{item}") is not None]
            candidates = subs if len(subs) == len(items) else [base, *subs]
        out |= {name for name in candidates if module_file(name) is not None}
    return out


@functools.lru_cache(maxsize=None)
def _direct_imports(name: str) -> frozenset[str]:
    path = module_file(name)
    return frozenset(imported_modules(path.read_text(), name)) if path is not None else frozenset()


@functools.lru_cache(maxsize=None)
def _module_closure(name: str) -> frozenset[str]:
    seen: set[str] = set()
    todo = [name]
    while todo:
        mod = todo.pop()
        if mod not in seen:
            seen.add(mod)
            todo += _direct_imports(mod) - seen
    return frozenset(seen)


def modules_closure(names: Iterable[str]) -> set[str]:
    """The project modules ``names`` and everything they import, transitively."""
    out: set[str] = set()
    for name in names:
        out |= _module_closure(name)
    return out


@functools.lru_cache(maxsize=None)
def _task_code(cls: type, stop: type, skip: tuple[str, ...] = ()) -> tuple[tuple[str, ...], frozenset[str]]:
    """Source texts of ``cls``, its bases below ``stop`` and the project functions they name (but those in
    ``skip``); the ``stages`` modules they run (transitively)."""
    texts: list[str] = []
    modules: set[str] = set()
    for klass in cls.__mro__:
        if klass is stop or not issubclass(klass, stop) or klass.__module__.split(".")[0] not in PACKAGES:
            continue
        src = textwrap.dedent(inspect.getsource(klass))
        texts.append(src)
        modules |= imported_modules(src, klass.__module__)
        module = sys.modules[klass.__module__]
        for name in sorted(set(re.findall(r"\b[A-Za-z_]\w*\b", src))):
            fn = None if name in skip else getattr(module, name, None)
            if inspect.isfunction(fn) and fn.__module__.split(".")[0] in PACKAGES:
                fn_src = textwrap.dedent(inspect.getsource(fn))
                texts.append(fn_src)
                modules |= imported_modules(fn_src, fn.__module__)
    return tuple(texts), frozenset(modules_closure(modules))


def code_modules(cls: type, stop: type, skip: tuple[str, ...] = ()) -> list[str]:
    """The ``stages`` modules whose source is part of the code fingerprint of task class ``cls`` (sorted)."""
    return sorted(_task_code(cls, stop, skip)[1])


@functools.lru_cache(maxsize=None)
def code_fingerprint(cls: type, stop: type, skip: tuple[str, ...] = ()) -> str:
    """Hash of the code run by task class ``cls`` (see the module docstring); ``stop``: the base not included;
    ``skip``: names of project functions the class refers to that the task at hand never calls."""
    texts, modules = _task_code(cls, stop, skip)
    h = hashlib.sha256()
    for text in texts:
        h.update(code_text(text).encode())
    for name in sorted(modules):
        path = module_file(name)
        h.update(name.encode() + b"\0" + code_text(path.read_text()).encode() + b"\0")  # type: ignore[union-attr]
    return h.hexdigest()[:16]

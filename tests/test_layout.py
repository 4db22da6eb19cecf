"""The layout of the tests: shared code lives in ``tests/helpers``, never in a test module or a conftest.

Read from the source with :mod:`ast` (nothing is imported): no file under ``tests/`` imports a test module
(``test_*``) or a ``conftest``; a conftest defines fixtures and pytest hooks only; nothing under
``benchmarks/`` imports ``tests``. Imports inside functions count, and relative imports are resolved.
"""

from __future__ import annotations

import ast
from collections.abc import Callable, Iterator
from pathlib import Path

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent
BENCHMARKS = ROOT / "benchmarks"


def sources(top: Path) -> list[Path]:
    return sorted(p for p in top.rglob("*.py") if "__pycache__" not in p.parts)


def package_of(path: Path) -> list[str]:
    """The dotted package a file's relative imports start from (``tests/a/b.py`` -> ``["tests", "a"]``)."""
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return parts[:-1]


def imported(source: str, package: list[str]) -> Iterator[tuple[int, str]]:
    """``(line, dotted name)`` of every module an import statement of ``source`` (a module of ``package``) may
    load: for ``from a import b``, both ``a`` and ``a.b`` (``b`` may be a module)."""
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package[: len(package) - node.level + 1]
                base = ".".join([*parts, *([base] if base else [])])
            if base:
                yield node.lineno, base
            for alias in node.names:
                yield node.lineno, f"{base}.{alias.name}" if base else alias.name


def imports_of(path: Path) -> Iterator[tuple[int, str]]:
    return imported(path.read_text(), package_of(path))


def is_test_module(name: str) -> bool:
    return any(part == "conftest" or part.startswith("test_") for part in name.split("."))


def offending(paths: list[Path], bad: Callable[[str], bool]) -> list[str]:
    """``file:line imports name`` for each import statement of ``paths`` that loads a ``bad`` module (the
    first such name of the statement)."""
    found: dict[tuple[Path, int], str] = {}
    for path in paths:
        for line, name in imports_of(path):
            if bad(name):
                found.setdefault((path, line), name)
    return [f"{path.relative_to(ROOT)}:{line} imports {name}" for (path, line), name in found.items()]


def is_fixture(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> bool:
    for dec in fn.decorator_list:
        target = dec.func if isinstance(dec, ast.Call) else dec
        if isinstance(target, ast.Attribute) and target.attr == "fixture":
            return True
        if isinstance(target, ast.Name) and target.id == "fixture":
            return True
    return False


def test_no_test_module_imports_another_test_module_or_a_conftest() -> None:
    found = offending(sources(TESTS), is_test_module)
    assert not found, "shared code belongs in tests/helpers:\n" + "\n".join(found)


def test_benchmarks_import_nothing_from_tests() -> None:
    assert sources(BENCHMARKS), BENCHMARKS
    found = offending(sources(BENCHMARKS), lambda name: name == "tests" or name.startswith("tests."))
    assert not found, "what a benchmark shares with the tests lives in benchmarks/ or the package:\n" + "\n".join(
        found)


def test_conftest_files_hold_fixtures_only() -> None:
    conftests = [p for p in sources(TESTS) if p.name == "conftest.py"]
    assert conftests
    found = []
    for path in conftests:
        body = ast.parse(path.read_text(), str(path)).body
        for node in body:
            if isinstance(node, ast.Import | ast.ImportFrom):
                continue
            if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) and node is body[0]:
                continue  # the docstring
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and (
                    is_fixture(node) or node.name.startswith("pytest_")):
                continue
            found.append(f"{path.relative_to(ROOT)}:{node.lineno} {type(node).__name__}"
                         f" {getattr(node, 'name', '')}".rstrip())
    assert not found, "a conftest keeps fixtures (and pytest hooks); the rest goes to tests/helpers:\n" + "\n".join(
        found)


def test_the_parse_sees_each_form_of_import() -> None:
    """The forms a shared helper used to be reached by, and relative ones, are all seen."""
    source = ("import tests.conftest\n"
              "from .test_engine import SIM\n"
              "from . import test_models\n"
              "from .. import conftest\n"
              "def f():\n"
              "    from tests.workers.learner.strategies.conftest import make_job\n"
              "from tests.helpers.engine import LEARN\n")
    found = [name for _, name in imported(source, ["tests", "orchestrator", "server"]) if is_test_module(name)]
    assert found == ["tests.conftest", "tests.orchestrator.server.test_engine",
                     "tests.orchestrator.server.test_engine.SIM", "tests.orchestrator.server.test_models",
                     "tests.orchestrator.conftest", "tests.workers.learner.strategies.conftest",
                     "tests.workers.learner.strategies.conftest.make_job"], found
    assert package_of(TESTS / "orchestrator" / "server" / "test_engine.py") == ["tests", "orchestrator", "server"]
    assert not is_test_module("tests.helpers.engine") and not is_test_module("unittest.mock")

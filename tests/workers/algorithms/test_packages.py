"""The numerics' subpackages: each re-exports its modules' public names and its docstring names them all."""

from __future__ import annotations

import importlib
import pkgutil
from types import ModuleType
from typing import get_args

import pytest

import workers.algorithms
from schemas.gpmpc import ConstraintMode
from workers.algorithms.mpc.options import Mode

SUBPACKAGES = ["gp", "pilco", "mpc", "meta", "bo", "qd"]


def _modules(package: ModuleType) -> list[ModuleType]:
    return [importlib.import_module(f"{package.__name__}.{m.name}") for m in pkgutil.iter_modules(package.__path__)]


def test_the_top_level_names_every_subpackage_and_module() -> None:
    doc = workers.algorithms.__doc__ or ""
    children = [m.name for m in pkgutil.iter_modules(workers.algorithms.__path__)]
    assert sorted(children) == sorted([*SUBPACKAGES, "costs"])
    for name in children:
        assert f"``{name}``" in doc, name


@pytest.mark.parametrize("name", SUBPACKAGES)
def test_a_subpackage_re_exports_its_modules_public_names(name: str) -> None:
    package = importlib.import_module(f"workers.algorithms.{name}")
    modules = _modules(package)
    module_names = {m.__name__.rsplit(".", 1)[1] for m in modules}
    public = {n for m in modules for n in m.__all__} - module_names  # a name never shadows a submodule
    assert set(package.__all__) == public
    doc = package.__doc__ or ""
    for module in modules:
        assert f"``{module.__name__.rsplit('.', 1)[1]}``" in doc, module.__name__
        for n in module.__all__:
            assert f"``{n}``" in doc, f"{module.__name__}.{n}"
            assert getattr(module, n) is not None
            if n not in module_names:
                assert getattr(package, n) is getattr(module, n), n


def test_the_schema_and_the_planner_share_the_constraint_modes() -> None:
    assert get_args(ConstraintMode) == get_args(Mode)

"""The four top-level packages ship in one distribution and import from this checkout."""

from __future__ import annotations

import importlib
import importlib.metadata
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", ["schemas", "robots", "orchestrator", "workers"])
def test_package_imports_from_this_checkout(name: str) -> None:
    mod = importlib.import_module(name)
    assert mod.__file__ is not None
    assert Path(mod.__file__).resolve().is_relative_to(ROOT), mod.__file__


def test_distribution_and_console_script() -> None:
    dist = importlib.metadata.distribution("gplab")
    assert any(ep.name == "gplab" and ep.value == "orchestrator.cli:main" for ep in dist.entry_points)
    torch_req = [r for r in dist.requires or [] if r.startswith("torch")]
    assert torch_req and "2.13.0" in torch_req[0]  # the range admits the CPU wheel on disk, nothing newer
    exe = shutil.which("gplab") or str(ROOT / ".venv" / "bin" / "gplab")
    out = subprocess.run([exe, "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "orchestrator" in out.stdout and "demo" in out.stdout


def test_orchestrator_cli_does_not_import_torch() -> None:
    code = ("import sys, orchestrator.cli, orchestrator.client.sdk, orchestrator.server.daemon; "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, timeout=60)
    assert out.stdout.strip() == "False", out.stderr


def _pins(path: Path) -> dict[str, str]:
    out: dict[str, str] = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith(("#", "-r")):
            name, _, version = line.partition("==")
            assert version, f"{path.name}: {line!r} is not an exact pin"
            out[canonicalize_name(name)] = version
    return out


@pytest.mark.parametrize(("lock", "extra"), [("requirements.lock", None), ("requirements-dev.lock", "dev")])
def test_lock_files_pin_every_dependency_inside_its_range(lock: str, extra: str | None) -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = [Requirement(r) for r in (project["optional-dependencies"][extra] if extra else project["dependencies"])]
    pins = _pins(ROOT / lock)
    if extra:
        assert (ROOT / lock).read_text().count("-r requirements.lock") == 1
        assert not set(pins) & set(_pins(ROOT / "requirements.lock")), "a pin appears in both lock files"
        pins.update(_pins(ROOT / "requirements.lock"))
    for req in reqs:
        name = canonicalize_name(req.name)
        assert name in pins, f"{lock} does not pin {req.name}; run `make lock`"
        assert req.specifier.contains(pins[name], prereleases=True), (
            f"{lock} pins {req.name}=={pins[name]}, outside pyproject's {req.specifier}; run `make lock`")
    assert pins["torch"] == "2.13.0"

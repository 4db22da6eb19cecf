"""Certificates and Zenoh configs for TLS tests: the deploy guide's recipe run with ``gplab certs``, and a
shipped config rewritten to the test's own certificates and ports."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from tests.helpers.ports import free_port
from tests.helpers.procs import ROOT


def gplab_certs(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "orchestrator", "certs", *args], cwd=ROOT, check=True, capture_output=True)


def make_certs(d: Path) -> None:
    """The deploy guide's recipe (deploy/README.md, step 1), with the test's own directory."""
    gplab_certs("init", "--dir", str(d))
    gplab_certs("issue", "orchestrator", "--role", "orchestrator", "--dir", str(d), "--host", "localhost", "127.0.0.1")
    gplab_certs("issue", "worker", "--role", "worker", "--dir", str(d))


def templated(src: Path, dst: Path, certs: Path, endpoint: str, plain: str | None = None) -> Path:
    """A shipped config with the test's certificates and endpoints: the lab's TLS endpoint (the one peers
    dial and the one the orchestrator listens on) becomes ``endpoint``, its loopback one ``plain`` (a free
    port unless given): the shipped ports are never bound by a test."""
    text = src.read_text().replace("/etc/gplab/tls", str(certs)).replace("tls/orchestrator.lab:7448", endpoint)
    text = text.replace("tls/0.0.0.0:7448", endpoint)
    text = text.replace("tcp/127.0.0.1:7447", plain or f"tcp/127.0.0.1:{free_port()}")
    assert ":7447" not in text and ":7448" not in text, text
    dst.write_text(text)
    return dst

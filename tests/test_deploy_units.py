"""The shipped systemd units: every ExecStart is a valid gplab command, and what it writes is writable there."""

from __future__ import annotations

import argparse
import configparser
import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from orchestrator.cli import build_parser
from orchestrator.client.sdk import Lab
from tests.helpers.procs import ROOT, ProcGroup, wait_ready
from tests.helpers.specs import make_spec
from workers.learner.service import build_parser as learner_parser
from workers.sim.service import build_parser as sim_parser

UNITS = Path(__file__).resolve().parents[1] / "deploy" / "systemd"
GPLAB = "/opt/gplab/.venv/bin/gplab"


def unit(name: str) -> configparser.SectionProxy:
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.optionxform = str  # type: ignore[assignment,method-assign]
    cp.read_string((UNITS / name).read_text())
    return cp["Service"]


def argv_of(service: configparser.SectionProxy, instance: str = "cartpole-1") -> list[str]:
    """The gplab argv of ExecStart, with systemd's specifiers and the worker unit's shell expanded."""
    line = service["ExecStart"].replace("%i", instance).replace("%H", "host1")
    argv = shlex.split(line)
    if argv[:2] == ["/bin/sh", "-c"]:
        inner = argv[2].replace(f'"$(echo {instance} | cut -d- -f1)"', instance.split("-")[0])
        argv = shlex.split(inner.removeprefix("exec "))
    assert argv[0] == GPLAB, argv
    return argv[1:]


def parse(argv: list[str]) -> argparse.Namespace:
    """``gplab``'s parser; for ``worker`` and ``learner`` (which ``gplab`` hands on) the service's own."""
    if argv[0] == "worker":
        return sim_parser().parse_args(argv[1:])
    if argv[0] == "learner":
        return learner_parser().parse_args(argv[1:])
    return build_parser().parse_args(argv)


@pytest.mark.parametrize("name", sorted(p.name for p in UNITS.glob("*.service")))
def test_each_unit_runs_a_valid_command_as_the_service_user(name: str) -> None:
    service = unit(name)
    assert service["User"] == "gplab" and service.get("NoNewPrivileges") == "true"
    args = parse(argv_of(service))  # argparse exits on an unknown or missing option
    data_dir = getattr(args, "data_dir", None)
    if service.get("ProtectSystem") == "strict" and data_dir is not None:
        writable = [f"/var/lib/{d}" for d in service.get("StateDirectory", "").split()]
        writable += service.get("ReadWritePaths", "").split()
        assert any(Path(data_dir).is_relative_to(w) for w in writable), (
            f"{name}: writes {data_dir}, which ProtectSystem=strict makes read-only (writable: {writable})")
    assert float(service["TimeoutStopSec"]) > 0


def test_workers_and_learners_keep_their_recordings() -> None:
    for name in ("gplab-worker@.service", "gplab-learner.service"):
        args = parse(argv_of(unit(name)))
        assert str(args.data_dir).startswith("/var/lib/gplab/"), name  # never the read-only working dir


def test_the_learner_may_finish_a_long_job_before_it_is_killed() -> None:
    # SIGTERM lets the learner finish the job in hand: a PILCO iteration took up to 149 s in the benchmarks
    assert float(unit("gplab-learner.service")["TimeoutStopSec"]) >= 600


@pytest.mark.integration
def test_the_worker_unit_runs_as_written_and_keeps_its_recordings(tmp_path: Path, endpoint: str) -> None:
    """The worker unit's ExecStart, as written, with the state dir at a temporary place: it joins the lab,
    runs a trial, its recording lands in the state directory, and SIGTERM ends it cleanly. (Not as the
    service's user: this machine's interpreter lives under /root, which no other user may enter.)"""
    state = tmp_path / "state"
    state.mkdir()
    argv = [a.replace("/var/lib/gplab", str(state)) for a in argv_of(unit("gplab-worker@.service"))]
    env = dict(os.environ, GPLAB_CONNECT=endpoint, PYTHONUNBUFFERED="1")
    env.pop("GPLAB_ZENOH_CONFIG", None)  # plain loopback here; the unit's TLS file is tested in test_tls
    group = ProcGroup(tmp_path / "logs")
    group.orchestrator(endpoint, tmp_path / "data")
    group.learner(endpoint)
    out = open(tmp_path / "logs" / "unit-worker.log", "ab")  # noqa: SIM115
    worker = subprocess.Popen([sys.executable, "-m", "orchestrator", *argv], cwd=ROOT, env=env, stdout=out,
                              stderr=subprocess.STDOUT)
    try:
        wait_ready(endpoint)
        with Lab.connect(endpoint) as lab:
            exp = lab.submit(make_spec(budget={"max_trials": 1}))
            assert exp.wait(timeout=60, poll_s=0.5).state == "done", group.logs()  # the unit's log is among them
            (w,) = [w for w in lab.workers() if w.descriptor.role == "sim"]
            assert w.descriptor.worker_id == "host1-cartpole-1"
        assert list((state / "recordings").rglob("*.rrd")), group.logs()
    finally:
        worker.terminate()
        try:
            code = worker.wait(30)
        finally:
            group.close()  # never leave the orchestrator and learner behind, whatever failed
    assert code == 0  # SIGTERM: the worker finishes and exits cleanly


@pytest.mark.parametrize("name", ["gplab-orchestrator.service", "gplab-router.service"])
def test_the_routers_run_with_the_lab_s_access_rules(name: str) -> None:
    args = parse(argv_of(unit(name)))
    assert args.acl == "/etc/gplab/acl.json" and args.zenoh_config is not None  # TLS and deny-by-default rules

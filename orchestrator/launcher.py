"""``gplab up`` and ``gplab demo``: the embedded default, all processes on this machine.

The launcher spawns the orchestrator, one worker per requested robot slot and the learners as child
processes (``subprocess``, each in its own session, before this process opens any Zenoh session),
waits for the router port, and on Ctrl-C or SIGTERM stops them in order: workers and learners first,
the orchestrator last, each with SIGTERM and a grace period before SIGKILL, so no orphan is left and
the database is consistent. Children also exit by themselves when the launcher disappears
(``GPLAB_PARENT_PID``). ``demo`` then submits a shipped example, shows progress and a short report.

Monitoring: every child saves its Rerun recordings under ``--data-dir``; ``--rerun-url`` streams them
live to a running viewer or hub, and ``--viewer`` first starts a headless hub (``rerun --serve-grpc``
on loopback, in its own process group) that viewers connect to, and stops it last.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from orchestrator.client.bus import is_loopback
from orchestrator.client.shell import ENV_PARENT, ExitCode, Settings, StopSignals
from robots.cards import robot_names
from schemas import keys

if TYPE_CHECKING:
    from schemas.specs import ExperimentSpec

log = logging.getLogger("gplab.launcher")

DEFAULT_DEMO_SPEC = "examples/cartpole-pilco-swingup.yaml"


def add_launcher_commands(sub: Any) -> None:
    for name, help_ in (("up", "start orchestrator, workers and a learner on this machine"),
                        ("demo", "`up`, then run an example experiment and report on it")):
        p = sub.add_parser(name, help=help_)
        p.add_argument("--robots", default=None,
                       help="robot=count[,robot=count] (default: cartpole=2 for up; for demo, workers of the "
                       "spec's robot, 2 or the BO batch size up to 4)")
        p.add_argument("--learners", type=int, default=1)
        Settings.add_flags(p, "data_dir")
        p.add_argument("--listen", default=None, help=f"orchestrator endpoint (default {keys.DEFAULT_ENDPOINT})")
        Settings.add_flags(p, "lab", help={"lab": None})
        p.add_argument("--lease-ttl", type=float, default=3.0)
        Settings.add_flags(p, "rerun_url", help={"rerun_url": "stream every process's Rerun recording live to this "
                                                 "gRPC server (default $GPLAB_RERUN_URL); .rrd files are always saved "
                                                 "under --data-dir"})
        p.add_argument("--viewer", action="store_true",
                       help="start a headless Rerun gRPC hub (rerun --serve-grpc) and stream to it; "
                       "watch with `rerun --connect URL`")
        p.add_argument("--viewer-port", type=int, default=9876, help="port of the hub started by --viewer")
        if name == "demo":
            p.add_argument("--spec", type=Path, default=None, help=f"spec to run (default {DEFAULT_DEMO_SPEC})")
            p.add_argument("--verbose", action="store_true", help="the processes' logs on the terminal too (by "
                           "default they go to <data-dir>/logs/ and the terminal shows one live display)")


def demo_robots(spec: ExperimentSpec) -> str:
    """The ``--robots`` value a demo of ``spec`` needs: its robot, two workers or the BO batch size (up to 4)."""
    batch = int(getattr(spec.algorithm, "batch_size", 1) or 1)
    return f"{spec.robot.name}={min(max(2, batch), 4)}"


def parse_robots(text: str) -> list[tuple[str, int]]:
    out = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, _, count = part.partition("=")
        try:
            n = int(count or "1")
        except ValueError:
            raise SystemExit(f"gplab: --robots: {part!r} is not robot=count") from None
        if n < 0:
            raise SystemExit(f"gplab: --robots: negative count in {part!r}")
        if keys.check_name(name, "robot") not in robot_names():  # the robots with a card
            raise SystemExit(f"gplab: --robots: unknown robot {name!r}; expected one of {', '.join(robot_names())}")
        out.append((name, n))
    return out


def _host_port(endpoint: str) -> tuple[str, int]:
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    if proto not in ("tcp", "tls") or not port.isdigit():
        raise SystemExit(f"gplab: --listen {endpoint!r}: expected tcp/HOST:PORT")
    if proto == "tcp" and not is_loopback(host.strip("[]").lower()):
        raise SystemExit(f"gplab: --listen {endpoint!r}: `up` and `demo` run the whole lab on this host and listen on "
                         "loopback only; for other hosts run `gplab orchestrator` with TLS (deploy/README.md)")
    return host.strip("[]"), int(port)


def wait_port(endpoint: str, timeout: float, proc: subprocess.Popen[bytes]) -> None:
    host, port = _host_port(endpoint)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"gplab: the orchestrator exited with code {proc.returncode}; see its log above")
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)
    raise SystemExit(f"gplab: the orchestrator did not open {endpoint} within {timeout:g} s")


def rerun_binary() -> str:
    """The ``rerun`` command of this environment (beside the interpreter), else the one on ``PATH``."""
    beside = Path(sys.executable).with_name("rerun")
    return str(beside) if beside.exists() else (shutil.which("rerun") or "rerun")


def start_hub(port: int, timeout: float = 20.0) -> tuple[subprocess.Popen[bytes], str]:
    """Start a headless Rerun gRPC hub on ``127.0.0.1:port`` in its own process group.

    Returns:
        The process (the group leader) and the URL the SDKs and viewers connect to.

    Raises:
        SystemExit: if it does not open its port in time.
    """
    argv = [rerun_binary(), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port)]
    proc = subprocess.Popen(argv, start_new_session=True, stdout=subprocess.DEVNULL)
    log.info("started rerun hub (pid %d): %s", proc.pid, " ".join(argv))
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"gplab: the rerun hub exited with code {proc.returncode} (is port {port} taken?)")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return proc, f"rerun+http://127.0.0.1:{port}/proxy"
        except OSError:
            time.sleep(0.1)
    stop_group(proc, 2.0)
    raise SystemExit(f"gplab: the rerun hub did not open port {port} within {timeout:g} s")


def stop_group(proc: subprocess.Popen[bytes], grace_s: float = 5.0) -> None:
    """SIGTERM a child's whole process group, SIGKILL what is left after ``grace_s`` (e.g. the hub,
    whose ``rerun`` launcher script runs the native server as its own child)."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    while time.monotonic() < deadline:
        proc.poll()
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break  # every member of the group is gone
        time.sleep(0.05)
    else:
        log.warning("process group %d did not stop in %g s; killing it", proc.pid, grace_s)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(grace_s)


class Processes:
    """The children of one launcher, stopped in order."""

    def __init__(self) -> None:
        self.orchestrator: subprocess.Popen[bytes] | None = None
        self.others: list[tuple[str, subprocess.Popen[bytes]]] = []
        self.hub: subprocess.Popen[bytes] | None = None
        #: Where the children's output goes (``<dir>/<name>.log``); ``None``: this terminal (``up``).
        self.log_dir: Path | None = None

    def spawn(self, name: str, argv: list[str]) -> subprocess.Popen[bytes]:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env[ENV_PARENT] = str(os.getpid())
        out = None
        if self.log_dir is not None:  # the demo's terminal shows its progress and report only
            self.log_dir.mkdir(parents=True, exist_ok=True)
            out = open(self.log_dir / f"{name.replace(' ', '-')}.log", "ab")  # noqa: SIM115 - the child's
        try:
            proc = subprocess.Popen([sys.executable, "-m", *argv], env=env, start_new_session=True, stdout=out,
                                    stderr=subprocess.STDOUT if out is not None else None)
        finally:
            if out is not None:
                out.close()  # the child holds its own descriptor
        log.info("started %s (pid %d)%s", name, proc.pid,
                 f", log in {self.log_dir / (name.replace(' ', '-') + '.log')}" if self.log_dir else "")
        return proc

    def stop(self, grace_s: float = 10.0) -> None:
        self._stop_group([p for _, p in self.others], grace_s)
        if self.orchestrator is not None:
            self._stop_group([self.orchestrator], grace_s)
        if self.hub is not None:
            stop_group(self.hub)
            self.hub = None

    @staticmethod
    def _stop_group(procs: list[subprocess.Popen[bytes]], grace_s: float) -> None:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for p in procs:
            try:
                p.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("pid %d did not stop in %g s; killing it", p.pid, grace_s)
                p.kill()
                p.wait()


def start_all(args: argparse.Namespace) -> tuple[Processes, str]:
    endpoint = args.listen or keys.DEFAULT_ENDPOINT
    data_dir: Path = args.data_dir
    data_dir.mkdir(parents=True, exist_ok=True)
    try:
        url = Settings.from_args(args).live_url()
    except ValueError as e:
        raise SystemExit(f"gplab: {e}") from None
    procs = Processes()
    if args.cmd == "demo" and not args.verbose:
        procs.log_dir = data_dir / "logs"
    if args.viewer:
        procs.hub, url = start_hub(args.viewer_port)
        args.rerun_url = url
    common = ["--data-dir", str(data_dir), "--lab", args.lab] + (["--rerun-url", url] if url else [])
    try:
        procs.orchestrator = procs.spawn("orchestrator", [
            "orchestrator", "orchestrator", "--listen", endpoint, *common, "--lease-ttl", str(args.lease_ttl)])
        wait_port(endpoint, 30.0, procs.orchestrator)
        for robot, n in parse_robots(args.robots):
            for k in range(n):
                procs.others.append((f"{robot}-{k}", procs.spawn(
                    f"{robot} worker {k}", ["workers.sim", "--robot", robot, "--connect", endpoint, *common])))
        for k in range(args.learners):
            procs.others.append((f"learner-{k}", procs.spawn(
                f"learner {k}", ["workers.learner", "--connect", endpoint, *common])))
    except BaseException:
        procs.stop()
        raise
    return procs, endpoint


def run_launcher(args: argparse.Namespace) -> int:
    spec: ExperimentSpec | None = None
    if args.cmd == "demo":  # a bad spec is refused before anything starts
        from robots.cards import load_spec
        from schemas.errors import SpecError

        args.spec = args.spec or Path(DEFAULT_DEMO_SPEC)
        try:
            spec = load_spec(args.spec)
        except (SpecError, OSError) as e:
            raise SystemExit(f"gplab: {e}") from None
        if args.robots is None:
            args.robots = demo_robots(spec)
    if args.robots is None:
        args.robots = "cartpole=2"
    stop = StopSignals(launched=False).install().requested
    procs, endpoint = start_all(args)
    code: int = ExitCode.OK
    if args.rerun_url:
        print(f"rerun: streaming live to {args.rerun_url}; watch with `rerun --connect {args.rerun_url}`",
              flush=True)
    try:
        if spec is not None:
            code = run_demo(args, spec, endpoint, stop)
        else:
            print(f"gplab is up on {endpoint} (lab {args.lab!r}, data in {args.data_dir}); Ctrl-C stops it",
                  flush=True)
            while not stop():
                assert procs.orchestrator is not None
                if procs.orchestrator.poll() is not None:
                    log.error("the orchestrator exited (code %s); stopping", procs.orchestrator.returncode)
                    code = ExitCode.FAILED
                    break
                for name, p in procs.others:
                    if p.poll() is not None and p.returncode not in (0, -signal.SIGTERM):
                        log.error("%s exited with code %s", name, p.returncode)
                        procs.others.remove((name, p))
                        break
                time.sleep(0.2)
    finally:
        print("gplab: stopping workers, learners and the orchestrator ...", flush=True)
        procs.stop()
        print("gplab: stopped cleanly", flush=True)
    return code


def run_demo(args: argparse.Namespace, spec: ExperimentSpec, endpoint: str, stop: Callable[[], bool]) -> int:
    from orchestrator.client.bus import wait_ready
    from orchestrator.client.console import LINE_EVENTS, format_status, progress_line
    from orchestrator.client.live import LiveView, follow
    from orchestrator.client.sdk import Lab

    spec_path = args.spec
    with Lab.connect(endpoint, args.lab) as lab:
        wait_ready(lab.session, args.lab)
        exp = lab.submit(spec)
        print(f"submitted {spec_path} as {exp.id}", flush=True)
        view = LiveView(exp.status(), lab.workers if sys.stdout.isatty() and not args.verbose else None)

        def stop_requested(ev: Any) -> None:
            if stop():
                raise KeyboardInterrupt

        def line(ev: Any) -> None:
            if ev.kind in LINE_EVENTS:
                print(progress_line(ev, view.best), flush=True)

        try:
            final = follow(exp.wait, view, sys.stdout, line, stop_requested, live=not args.verbose, poll_s=0.5)
        except KeyboardInterrupt:
            print("interrupted; the experiment stays in the database and resumes with `gplab up`", flush=True)
            return ExitCode.INTERRUPTED
        trials = exp.trials()
        print("\n=== gplab demo report ===")
        print(format_status(final))
        done = [t for t in trials if t.result is not None]
        wins = sum(1 for t in done if t.result and t.result.success)
        print(f"trials: {len(done)} done of {len(trials)}; successes: {wins}")
        b = exp.best()
        if b is not None and b.result is not None:
            print(f"best trial: {b.index} with total cost {b.result.total_cost:.3f} ({b.spec.policy.kind} policy)")
        print(f"database: {args.data_dir / 'gplab.db'}")
        print(f"trial files (MCAP): {final.data_dir}/trials/")
        print(f"rerun recordings: {final.data_dir}/rerun/ (gplab view {exp.id} --data-dir {args.data_dir})")
        report_dir = Path(str(final.data_dir)) / "report"
        rep = subprocess.run([sys.executable, "-m", "workers.monitoring.report", exp.id, "--out", str(report_dir),
                              "--connect", endpoint, "--lab", args.lab, "--log-level", "WARNING"],
                             capture_output=True, text=True, timeout=300)
        if rep.returncode == 0:
            print(f"report (PNG plots + summary.md): {report_dir}/")
        else:
            print(f"report failed: {rep.stderr.strip()[-500:]}")
        return ExitCode.OK if final.state == "done" else ExitCode.FAILED

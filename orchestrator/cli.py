"""The ``gplab`` command line: daemon, client commands, and the all-in-one launcher.

``gplab orchestrator`` runs the daemon in this process. ``gplab worker`` and ``gplab learner``
replace this process with ``python -m workers.sim`` / ``python -m workers.learner`` (so client
commands start fast and this package never imports torch or MuJoCo). ``gplab up`` and
``gplab demo`` live in :mod:`orchestrator.launcher`. Every client command takes ``--connect``
(default ``GPLAB_CONNECT`` or the local orchestrator) and ``--lab``; a refusal prints the
orchestrator's reason and exits non-zero. Monitoring: ``gplab view`` opens an experiment's ``.rrd``
files in the Rerun viewer (or prints the command without a display); ``gplab replay`` and
``gplab report`` need MuJoCo / MCAP parsing and exec ``python -m workers.monitoring.replay`` /
``python -m workers.monitoring.report``, like ``gplab worker``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shlex
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

from orchestrator.client.shell import ExitCode, Settings, StopSignals
from orchestrator.lab_commands import add_lab_commands, run_acl, run_certs
from orchestrator.server.limits import Limits
from schemas import keys
from schemas.errors import GplabError, NotFoundError, SpecError, UnavailableError
from schemas.messages import MAX_TRIALS_PAGE, TRIALS_PAGE

if TYPE_CHECKING:
    from orchestrator.client.sdk import Lab
    from schemas.messages import TrialRecord

#: Commands that replace this process with a module of the ``workers`` package (torch / MuJoCo / MCAP).
EXEC_MODULES = {"worker": "workers.sim", "learner": "workers.learner", "replay": "workers.monitoring.replay",
                "report": "workers.monitoring.report"}


def print_trials(lab: Lab, args: argparse.Namespace) -> ExitCode:
    """``gplab trials``: the trials from ``--since`` on, a page of ``--page`` per request, each page printed as
    it arrives (``--json``: one list at the end), at most ``--limit`` of them (then where to go on from)."""
    from orchestrator.client.console import format_trial

    if not 1 <= args.page <= MAX_TRIALS_PAGE or args.since < 0 or (args.limit is not None and args.limit < 0):
        print(f"gplab trials: --page must be 1 to {MAX_TRIALS_PAGE}, --since and --limit >= 0", file=sys.stderr)
        return ExitCode.REFUSED
    left = args.limit
    shown: list[TrialRecord] = []
    more_from: int | None = None
    for page in lab.experiment(args.experiment_id).trial_pages(since=args.since, limit=args.page):
        if left is not None and len(page) > left:
            more_from = page[left].index
            page = page[:left]
        for t in [] if args.json else page:
            print(format_trial(t), flush=True)
        shown += page if args.json else []
        if left is not None:
            left -= len(page)
            if more_from is not None or left == 0:
                break
    if args.json:
        print(json.dumps([t.model_dump(mode="json") for t in shown], indent=2))
    elif more_from is not None:
        print(f"... more trials from {more_from}: gplab trials {args.experiment_id} --since {more_from}")
    return ExitCode.OK


def _client_args(p: argparse.ArgumentParser) -> None:
    Settings.add_flags(p, "connect", "lab")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="gplab", description="gplab: a lab platform for data-efficient robot learning")
    Settings.add_flags(ap, "log_level")
    sub = ap.add_subparsers(dest="cmd", required=True)

    p = sub.add_parser("orchestrator", help="run the orchestrator daemon (Zenoh router + SQLite)")
    p.add_argument("--listen", action="append", default=None, help=f"endpoint to listen on, added to the "
                   f"--zenoh-config file's (default {keys.DEFAULT_ENDPOINT}; repeatable). An endpoint beyond "
                   "loopback that authenticates nobody (plain tcp/udp/ws, or tls/quic without client certificates) "
                   "is refused unless a password is set (see --insecure)")
    p.add_argument("--insecure", action="store_true",
                   help="allow an endpoint beyond loopback that authenticates nobody (no client certificates, no "
                   "password), with a warning")
    p.add_argument("--acl", default=None, metavar="FILE",
                   help="the bus's access control (JSON from `gplab acl`): only the orchestrator serves orch/* "
                   "and publishes events, each worker leases only under its own identity, users never lease; "
                   "everything else is denied")
    Settings.add_flags(p, "data_dir", "lab", help={"lab": None})
    p.add_argument("--lease-ttl", type=float, default=3.0, help="seconds a lease lives without renewal")
    p.add_argument("--zenoh-config", default=None, help="a Zenoh JSON5 config (TLS, auth) to start from")
    p.add_argument("--sync", default="full", choices=["full", "normal"],
                   help="SQLite durability: full (survives power loss, default) or normal (survives crashes)")
    p.add_argument("--no-rerun", action="store_true", help="do not record the orchestrator's Rerun telemetry")
    defaults = Limits()
    p.add_argument("--max-running-experiments", type=int, default=defaults.max_running_experiments,
                   help="experiments running at once; a submit beyond is refused 'busy'")
    p.add_argument("--max-inbox", type=int, default=defaults.max_inbox,
                   help="requests waiting for the engine; beyond, requests are refused 'busy'")
    p.add_argument("--max-parked", type=int, default=defaults.max_parked, help="long polls parked at once")
    p.add_argument("--max-workers", type=int, default=defaults.max_workers, help="worker rows kept")
    p.add_argument("--max-inflight-mib", type=float, default=defaults.max_inflight_bytes / 2**20,
                   help="MiB of request payloads held between arrival and answer (queued, being decoded, waiting "
                   "for the engine); beyond, requests are refused 'busy'")
    p.add_argument("--check", action="store_true",
                   help="verify the database and every trial / model file against what was committed, remove "
                   "orphan temporary files, and exit (0: all good) instead of serving")
    Settings.add_flags(p, "rerun_url")

    for name, help_ in (("worker", "run a simulated robot worker"), ("learner", "run a learner service"),
                        ("replay", "log a recorded trial (MCAP) to Rerun: replay TRIAL.mcap [--out F.rrd] "
                         "[--rerun-url URL]"),
                        ("report", "plots and a markdown summary of an experiment: report ID [--out DIR] "
                         "[--connect EP]")):
        p = sub.add_parser(name, help=help_, add_help=False)
        p.add_argument("rest", nargs=argparse.REMAINDER)

    p = sub.add_parser("view", help="open an experiment's Rerun recordings (.rrd) in the viewer")
    p.add_argument("experiment_id")
    Settings.add_flags(p, "data_dir")
    p.add_argument("--print", dest="print_only", action="store_true",
                   help="only print the viewer command (the default when there is no display)")

    from orchestrator.launcher import add_launcher_commands

    add_launcher_commands(sub)

    p = sub.add_parser("submit", help="submit an experiment spec (YAML or JSON)")
    p.add_argument("spec", type=Path)
    p.add_argument("--wait", action="store_true", help="follow it until it ends")
    _client_args(p)
    p = sub.add_parser("status", help="experiments and their state")
    p.add_argument("experiment_id", nargs="?")
    p.add_argument("--json", action="store_true")
    _client_args(p)
    p = sub.add_parser("trials", help="the trials of one experiment (paged: each page prints as it arrives)")
    p.add_argument("experiment_id")
    p.add_argument("--json", action="store_true")
    p.add_argument("--since", type=int, default=0, help="the first trial index (default 0)")
    p.add_argument("--limit", type=int, default=None, help="print at most this many trials (default: all)")
    p.add_argument("--page", type=int, default=TRIALS_PAGE,
                   help=f"trials per request, 1 to {MAX_TRIALS_PAGE} (default {TRIALS_PAGE})")
    _client_args(p)
    p = sub.add_parser("watch", help="a live progress bar for one experiment")
    p.add_argument("experiment_id")
    _client_args(p)
    p = sub.add_parser("cancel", help="cancel an experiment")
    p.add_argument("experiment_id")
    _client_args(p)
    p = sub.add_parser("workers", help="workers and learners known to the orchestrator")
    p.add_argument("--json", action="store_true")
    _client_args(p)
    p = sub.add_parser("models", help="the named models (meta-RL): who holds each, the artifact it points to")
    p.add_argument("name", nargs="?", help="only this model")
    p.add_argument("--json", action="store_true")
    _client_args(p)
    add_lab_commands(sub)
    return ap


# ---------------------------------------------------------------------------------------- commands


def run_check(data_dir: Path) -> int:
    """``gplab orchestrator --check``: 0 when the database and every file check out, 1 otherwise."""
    from orchestrator.server.check import DataDirBusy, check, data_dir_lock

    try:
        with data_dir_lock(data_dir):
            rep = check(data_dir)
    except DataDirBusy as e:
        print(f"gplab: {e}; stop it first", file=sys.stderr)
        return ExitCode.REFUSED
    for line in rep.lines():
        print(line)
    return ExitCode.OK if rep.ok else ExitCode.FAILED


def run_orchestrator(args: argparse.Namespace) -> int:
    from orchestrator.client.bus import OpenBindError
    from orchestrator.server.check import DataDirBusy
    from orchestrator.server.daemon import Orchestrator

    if args.check:
        return run_check(args.data_dir)
    try:
        url = Settings.from_args(args).live_url()
    except ValueError as e:
        raise SystemExit(f"gplab: {e}") from None
    try:
        limits = Limits(max_inbox=args.max_inbox, max_parked=args.max_parked, max_workers=args.max_workers,
                        max_running_experiments=args.max_running_experiments,
                        max_inflight_bytes=round(args.max_inflight_mib * 2**20))
        orch = Orchestrator(args.data_dir, args.listen, args.lab, args.lease_ttl,
                            args.zenoh_config, args.sync, rerun_url=url, monitor=not args.no_rerun,
                            limits=limits, insecure=args.insecure, acl_file=args.acl).start()
    except OpenBindError as e:
        print(f"gplab: {e}", file=sys.stderr)
        return ExitCode.REFUSED
    except (DataDirBusy, ValueError) as e:
        raise SystemExit(f"gplab: {e}") from None
    return serve(orch, StopSignals().install().requested)


class Served(Protocol):
    """What :func:`serve` watches: a started orchestrator."""

    @property
    def crashed(self) -> BaseException | None: ...

    def close(self) -> None: ...


def serve(orch: Served, stop: Callable[[], bool], poll_s: float = 0.2, name: str = "orchestrator") -> int:
    """Run until asked to stop (0) or until the engine thread dies (1, within ``poll_s``: a supervisor
    such as systemd then restarts the orchestrator instead of leaving a router that answers nothing)."""
    log = logging.getLogger(f"gplab.{name}")
    code = ExitCode.OK
    try:
        while not stop():
            if orch.crashed is not None:
                code = ExitCode.FAILED
                break
            time.sleep(poll_s)
    finally:
        orch.close()
        if code:
            log.critical("%s stopped: its engine thread died (%s)", name, orch.crashed)
        else:
            log.info("%s stopped cleanly", name)
    return code


def run_client(args: argparse.Namespace) -> int:
    from orchestrator.client.console import format_models, format_status, format_worker, watch
    from orchestrator.client.sdk import Lab

    settings = Settings.from_args(args)
    with Lab.connect(settings.endpoint(), settings.lab) as lab:
        if args.cmd == "submit":
            exp = lab.submit(args.spec)
            print(exp.id)
            if args.wait:
                final = watch(lab, exp.id)
                return ExitCode.OK if final.state == "done" else ExitCode.FAILED
        elif args.cmd == "status":
            reply = lab.status()
            if reply.storage_full:
                print("WARNING: the orchestrator's data disk is full: nothing new is leased and completions wait "
                      "until space returns", file=sys.stderr)
            exps = [lab.experiment(args.experiment_id).status()] if args.experiment_id else reply.experiments
            if args.json:
                print(json.dumps([e.model_dump(mode="json") for e in exps], indent=2))
            elif not exps:
                print("no experiments yet")
            else:
                for e in exps:
                    print(format_status(e))
        elif args.cmd == "trials":
            return print_trials(lab, args)
        elif args.cmd == "watch":
            final = watch(lab, args.experiment_id)
            return ExitCode.OK if final.state == "done" else ExitCode.FAILED
        elif args.cmd == "cancel":
            print(format_status(lab.experiment(args.experiment_id).cancel()))
        elif args.cmd == "workers":
            ws = lab.workers()
            if args.json:
                print(json.dumps([w.model_dump(mode="json") for w in ws], indent=2))
            elif not ws:
                print("no workers have connected")
            for w in [] if args.json else ws:
                print(format_worker(w))
        elif args.cmd == "models":
            models = lab.models(args.name)
            if args.json:
                print(json.dumps([m.model_dump(mode="json") for m in models], indent=2))
            elif not models:
                print("no named models yet (a spec registers one with model: {save_as: NAME})")
            for line in [] if args.json or not models else format_models(models):
                print(line)
    return ExitCode.OK


def run_router(args: argparse.Namespace) -> int:
    """``gplab router``: 0 when stopped, 2 when its config is refused."""
    from orchestrator.client.bus import OpenBindError
    from orchestrator.router import Router

    try:
        router = Router(args.listen, args.connect, args.zenoh_config, args.insecure, args.acl)
    except (OpenBindError, ValueError) as e:
        print(f"gplab: {e}", file=sys.stderr)
        return ExitCode.REFUSED
    return serve(router, StopSignals().install().requested, name="router")


def has_display() -> bool:
    """Whether a viewer window could open here (an X11 or Wayland display is set)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def view_command(data_dir: Path, experiment_id: str) -> list[str]:
    """The viewer command opening every saved ``.rrd`` part of one experiment.

    Raises:
        NotFoundError: no recording was saved for it under ``data_dir``.
    """
    from orchestrator.launcher import rerun_binary
    from orchestrator.telemetry.monitor import recording_files, rerun_dir

    files = recording_files(data_dir, experiment_id)
    if not files:
        raise NotFoundError(f"no Rerun recordings of {experiment_id!r} in {rerun_dir(data_dir, experiment_id)}")
    return [rerun_binary(), *map(str, files)]


def run_view(args: argparse.Namespace) -> int:
    cmd = view_command(args.data_dir, args.experiment_id)
    if args.print_only or not has_display():
        if not args.print_only:
            print("gplab view: no display ($DISPLAY / $WAYLAND_DISPLAY unset); run this where there is one:",
                  file=sys.stderr)
        print(shlex.join(cmd))
        return ExitCode.OK
    os.execvp(cmd[0], cmd)
    return ExitCode.OK  # not reached


def exec_target(argv: Sequence[str]) -> tuple[str, list[str]] | None:
    """``(module, its argv)`` when the command is one that execs a ``workers`` module, else ``None``.

    Decided before argparse, which would take the module's own options (``--robot``, ``--help``)
    for the ``gplab`` parser's. A leading ``--log-level LEVEL`` is handed on.
    """
    args, pre = list(argv), []
    while args and args[0].startswith("--log-level"):
        pre += args[:1] if "=" in args[0] else args[:2]
        args = args[1:] if "=" in args[0] else args[2:]
    if args and args[0] in EXEC_MODULES:
        return EXEC_MODULES[args[0]], [*args[1:], *pre]
    return None


def main(argv: Sequence[str] | None = None) -> int:
    target = exec_target(sys.argv[1:] if argv is None else argv)
    if target is not None:
        module, rest = target
        os.execv(sys.executable, [sys.executable, "-m", module, *rest])
    args = build_parser().parse_args(argv)
    Settings.from_args(args).configure_logging()
    try:
        if args.cmd == "orchestrator":
            return run_orchestrator(args)
        if args.cmd == "view":
            return run_view(args)
        if args.cmd == "certs":
            return run_certs(args)
        if args.cmd == "router":
            return run_router(args)
        if args.cmd == "acl":
            return run_acl(args)
        if args.cmd in ("up", "demo"):
            from orchestrator.launcher import run_launcher

            return run_launcher(args)
        return run_client(args)
    except SpecError as e:
        print(f"gplab: refused: {e}", file=sys.stderr)
        return ExitCode.REFUSED
    except UnavailableError as e:
        print(f"gplab: {e}", file=sys.stderr)
        return ExitCode.UNAVAILABLE
    except GplabError as e:
        print(f"gplab: {e}", file=sys.stderr)
        return ExitCode.REFUSED
    except KeyboardInterrupt:
        return ExitCode.INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())

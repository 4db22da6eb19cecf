"""Chaos soak: the scheduling promise under random faults, checked against the database and the files.

Three experiments run at once (random search on the cart-pole, trials of 1 s paced at real time, many
attempts allowed) on 4 sim workers and 2 learners, while a seeded generator injects faults: SIGKILL of
a worker, a learner or the orchestrator (each restarted after a moment), SIGSTOP of a busy worker for
a few seconds (then SIGCONT), and a full data disk for a few seconds (the data dir is a tmpfs the
script mounts, as root). A fault starts every ``--gap`` seconds on average and runs in its own thread,
so faults overlap (never two on one target). When every experiment has ended it stops the
orchestrator and checks:

* every experiment ended ``done`` with its whole budget of trials ``done`` (0 trials lost);
* no trial has more than one completed job (0 counted twice);
* every trial's MCAP file has the size and sha256 recorded at commit (``gplab orchestrator --check``);
* a SIGSTOP of a worker holding a lease requeues it within lease TTL + 0.5 s (p99; measured from the
  SIGSTOP to the orchestrator's "requeued" event for that worker), over the stops during which the
  orchestrator was up and its disk not full; beside it the figure over all stops and per cause (a full disk
  no longer holds requeues; a lease live across a restart whose worker never came back waits out the restart
  grace, and a worker stopped while the orchestrator was down cannot be requeued before it is back: a restart
  counts from the kill until the orchestrator answers again);
* all ``--faults`` faults were injected before the experiments ended.

Faults include **oversize messages**: a burst of requests at once, one just over the message bound
and two large malformed ones under it (18 MB, the size that once held the engine for seconds), each of
which must be refused with a clear code while the lab goes on (their answers are counted by code; those
sent while the orchestrator was down or starting are counted apart: nothing served them).
A second phase then runs a **strict experiment** (``max_attempts: 1``, ``--strict-trials`` trials) under
full disks and oversize messages only: a finished result must survive every "retry" refusal, so every
trial of it must end ``done`` -- one attempt spent on a full disk or a stalled engine fails it for good.

    python benchmarks/chaos.py [--faults 100] [--trials 200] [--seed 0] [--ttl 2.0] [--strict-trials 40]

Prints JSON and writes ``benchmarks/results/chaos.json`` (``--results``). ``tests/integration`` runs a
short version (20 faults).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from chaos_checks import (  # noqa: E402
    most_at_once,
    oversize_figures,
    percentiles,
    requeue_latencies,
    verify,
)
from chaos_specs import oversize_payloads, specs, strict_spec  # noqa: E402
from harness import free_port  # noqa: E402
from provenance import commit  # noqa: E402

from orchestrator.client.bus import Client, query  # noqa: E402
from orchestrator.client.sdk import Lab  # noqa: E402
from schemas import keys  # noqa: E402
from schemas.endpoints import parse  # noqa: E402
from schemas.errors import GplabError, UnavailableError  # noqa: E402
from schemas.messages import ProgressEvent  # noqa: E402

FAULTS = {"kill_worker": 3, "kill_learner": 1, "kill_orchestrator": 1, "stop_worker": 3, "disk_full": 1,
          "oversize": 1}
#: The faults of the strict phase (``max_attempts: 1``): none of them may cost a trial its one attempt.
STRICT_FAULTS = {"disk_full": 1, "oversize": 1}


class Lab3:
    """The processes of the soak, restartable by name."""

    def __init__(self, tmp: Path, data: Path, endpoint: str, workers: int, learners: int, ttl: float) -> None:
        self.tmp, self.data, self.endpoint, self.ttl = tmp, data, endpoint, ttl
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.names = ["orchestrator"] + [f"worker-{k}" for k in range(workers)] + [f"learner-{k}" for k in
                                                                                     range(learners)]
        for name in self.names:
            self.start(name)

    def argv(self, name: str) -> list[str]:
        py = sys.executable
        if name == "orchestrator":
            return [py, "-m", "orchestrator", "orchestrator", "--listen", self.endpoint, "--data-dir", str(self.data),
                    "--lease-ttl", str(self.ttl), "--no-rerun"]
        if name.startswith("worker"):
            return [py, "-m", "workers.sim", "--robot", "cartpole", "--connect", self.endpoint, "--id", f"chaos-{name}",
                    "--realtime", "1.0", "--data-dir", str(self.tmp / "rrd")]
        return [py, "-m", "workers.learner", "--connect", self.endpoint, "--id", f"chaos-{name}",
                "--data-dir", str(self.tmp / "rrd")]

    def start(self, name: str) -> None:
        log = open(self.tmp / f"{name}.log", "ab")  # noqa: SIM115 - lives as long as the child
        env = dict(os.environ, PYTHONUNBUFFERED="1", GPLAB_LOG="WARNING", OMP_NUM_THREADS="1")
        self.procs[name] = subprocess.Popen(self.argv(name), cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=env,
                                            start_new_session=True)

    def signal(self, name: str, sig: int) -> None:
        p = self.procs[name]
        if p.poll() is None:
            os.kill(p.pid, sig)

    def kill(self, name: str) -> None:
        self.signal(name, signal.SIGKILL)
        self.procs[name].wait(10)

    def close(self) -> None:
        for name in reversed(self.names):
            p = self.procs[name]
            if p.poll() is None:
                os.kill(p.pid, signal.SIGCONT)
                p.terminate()
        for p in self.procs.values():
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


class Events:
    """Every progress event of the experiments (a subscriber on a client that rejoins after restarts)."""

    def __init__(self, client: Client) -> None:
        self.requeued: list[tuple[float, str]] = []  # (receipt wall time, message)
        self.lock = threading.Lock()
        self.sub = client.session.declare_subscriber(keys.events_all(client.lab), self._on)

    def _on(self, sample: Any) -> None:
        try:
            ev = parse(ProgressEvent, sample.payload.to_bytes())
        except Exception:
            return
        if ev.kind == "requeued":
            with self.lock:
                self.requeued.append((time.time(), ev.message))


def busy_workers(lab: Lab | None) -> list[str]:
    if lab is None:
        return []
    try:
        return [w.descriptor.worker_id for w in lab.workers() if w.alive and w.busy and w.descriptor.role == "sim"]
    except Exception:
        return []


class Injector:
    """Draws faults from a seeded generator and runs each in its own thread, so faults overlap (a worker
    stopped while another is killed and the disk is full), never two at once on the same target."""

    def __init__(self, rng: random.Random, procs: Lab3, lab: Lab, mnt: Path | None) -> None:
        self.rng, self.procs, self.lab, self.mnt = rng, procs, lab, mnt
        self.faults = dict(FAULTS)  # the kinds drawn now, by weight (the strict phase narrows them)
        self.log: list[dict[str, Any]] = []
        self.oversize: list[dict[str, Any]] = []  # each oversize request: label, answer code, seconds
        self.stops: list[tuple[float, float, str]] = []  # (SIGSTOP, SIGCONT, worker id)
        # (from, to, kind): orchestrator killed .. restarted, disk filled .. freed
        self.blocked: list[tuple[float, float, str]] = []
        self.busy: set[str] = set()
        self.lock = threading.Lock()
        self.threads: list[threading.Thread] = []

    def inject(self, kind: str | None = None) -> bool:
        """Start one fault, of ``kind`` or drawn (``False`` when it has no free target; the draw counts as
        nothing)."""
        kinds = [k for k in self.faults if self.mnt is not None or k != "disk_full"]
        kind = kind or self.rng.choices(kinds, weights=[self.faults[k] for k in kinds])[0]
        with self.lock:
            if kind in ("kill_worker", "stop_worker", "kill_learner"):
                prefix = "learner" if kind == "kill_learner" else "worker"
                free = [n for n in self.procs.names if n.startswith(prefix) and n not in self.busy]
                if kind == "stop_worker":
                    held = [f"worker-{w.split('-')[-1]}" for w in busy_workers(self.lab)]
                    free = [n for n in held if n not in self.busy] or free
                target = self.rng.choice(free) if free else None
            else:
                target = {"kill_orchestrator": "orchestrator", "oversize": "bus"}.get(kind, "disk")
                target = None if target in self.busy else target
            if target is None:
                return False
            self.busy.add(target)
            # the durations are drawn here, in the one thread, so a seed gives one sequence of faults
            pause = {"kill_worker": (0.2, 1.0), "kill_learner": (0.2, 1.0), "kill_orchestrator": (0.3, 1.5),
                     "stop_worker": (self.procs.ttl + 0.6, self.procs.ttl + 1.5), "disk_full": (1.5, 3.0),
                     "oversize": (0.0, 0.0)}[kind]
            hold = self.rng.uniform(*pause)
        th = threading.Thread(target=self._run, args=(kind, target, hold), daemon=True)
        th.start()
        self.threads.append(th)
        return True

    def _run(self, kind: str, target: str, hold: float) -> None:
        t = time.time()
        entry: dict[str, Any] = {"t": round(t, 3), "kind": kind, "target": target, "hold_s": round(hold, 2)}
        try:
            if kind in ("kill_worker", "kill_learner"):
                self.procs.kill(target)
                time.sleep(hold)
                self.procs.start(target)
            elif kind == "kill_orchestrator":
                self.procs.kill(target)
                time.sleep(hold)
                self.procs.start(target)
                back = self._answered()  # it is back when it answers (start-up and reconnection: seconds)
                entry["down_s"] = round(back - t, 2)
                with self.lock:
                    self.blocked.append((t, back, "restart"))
            elif kind == "stop_worker":
                held = f"chaos-{target}" in busy_workers(self.lab)
                self.procs.signal(target, signal.SIGSTOP)
                time.sleep(hold)
                self.procs.signal(target, signal.SIGCONT)
                if held:
                    with self.lock:
                        self.stops.append((t, time.time(), f"chaos-{target}"))
                entry["held_a_lease"] = held
            elif kind == "oversize":
                entry["answers"] = self._oversize()
            else:
                assert self.mnt is not None
                st = os.statvfs(self.mnt)
                filler = self.mnt / f"filler-{uuid.uuid4().hex[:6]}"
                try:
                    with open(filler, "wb") as f:
                        f.write(b"\0" * (st.f_bavail * st.f_frsize))
                except OSError:
                    pass  # full: as intended
                time.sleep(hold)
                filler.unlink(missing_ok=True)
                with self.lock:
                    self.blocked.append((t, time.time() + 0.1, "disk_full"))  # + the look for space (0.1 s)
        finally:
            with self.lock:
                self.busy.discard(target)
                self.log.append(entry)

    def _answered(self, limit_s: float = 60.0) -> float:
        """The wall time the orchestrator first answers a status call after a restart (at most ``limit_s``)."""
        give_up = time.monotonic() + limit_s
        while time.monotonic() < give_up:
            with contextlib.suppress(Exception):
                self.lab.status()
                break
            time.sleep(0.05)
        return time.time()

    def _oversize(self) -> dict[str, str]:
        """Send one oversize burst at once (a thread per request) and record each answer's code."""
        got: dict[str, str] = {}

        def send(label: str, endpoint: str, payload: bytes) -> None:
            t0, sent = time.monotonic(), time.time()
            try:
                query(self.lab.client.session, keys.orch(self.lab.client.lab, endpoint), payload, timeout=15.0)
                code, why = "accepted", ""
            except UnavailableError as e:  # no answer in time: the stall this fault looks for
                code, why = "no_answer" if "within" in str(e) else e.code, str(e)
            except GplabError as e:
                code, why = e.code, str(e)
            except Exception as e:  # the session itself failed: as bad as no answer
                code, why = f"error: {type(e).__name__}", str(e)
            got[label] = code
            with self.lock:
                self.oversize.append({"label": label, "code": code, "s": round(time.monotonic() - t0, 3),
                                      "t": round(sent, 3), "message": why[:160]})

        senders = [threading.Thread(target=send, args=p, daemon=True) for p in oversize_payloads()]
        for th in senders:
            th.start()
        for th in senders:
            th.join(60)
        return got

    def join(self) -> None:
        for th in self.threads:
            th.join(60)


def submit(lab: Lab, spec: Any) -> None:
    """Submit, retrying while the orchestrator is still starting (a retried submit makes one experiment)."""
    while True:
        try:
            lab.submit(spec)
            return
        except Exception:
            time.sleep(0.5)


def run_until_ended(lab: Lab, chaos: Injector, rng: random.Random, faults: int, gap: float, deadline: float) -> None:
    """Inject faults (up to ``faults`` in all, one every ``gap`` s on average) until no experiment runs."""
    while time.monotonic() < deadline:
        try:
            states = [e.state for e in lab.experiments()]
        except Exception:
            states = ["running"]
        if states and all(s != "running" for s in states):
            return
        if len(chaos.threads) < faults:
            time.sleep(rng.expovariate(1.0 / gap))
            chaos.inject()
        else:
            time.sleep(0.5)


def mount_tmpfs(size_mb: int) -> Path | None:
    if os.geteuid() != 0:
        return None
    mnt = Path(tempfile.gettempdir()) / f"gplab-chaos-{os.getpid()}-{uuid.uuid4().hex[:6]}"
    mnt.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "gplab-chaos", str(mnt)], check=True)
    return mnt


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--faults", type=int, default=100)
    ap.add_argument("--trials", type=int, default=200, help="trials of the three experiments together")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=4)
    ap.add_argument("--learners", type=int, default=2)
    ap.add_argument("--ttl", type=float, default=2.0, help="the orchestrator's lease TTL (s)")
    ap.add_argument("--timeout", type=float, default=1800.0)
    ap.add_argument("--gap", type=float, default=0.4, help="mean seconds between fault starts (faults overlap)")
    ap.add_argument("--strict-trials", type=int, default=40,
                    help="trials of the strict phase (max_attempts 1, full disks and oversize messages); 0: none")
    ap.add_argument("--strict-gap", type=float, default=1.5, help="mean seconds between the strict phase's faults")
    ap.add_argument("--results", type=Path, default=ROOT / "benchmarks" / "results" / "chaos.json")
    args = ap.parse_args()
    rng = random.Random(args.seed)
    tmp = Path(tempfile.mkdtemp(prefix="gplab-chaos-"))
    mnt = mount_tmpfs(256)
    data = (mnt or tmp) / "data"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    load_before = os.getloadavg()[0]
    procs = Lab3(tmp, data, endpoint, args.workers, args.learners, args.ttl)
    t0 = time.monotonic()
    client = Client.connect(endpoint, timeout=10.0, wait_forever=True)
    lab = Lab(client)
    events = Events(client)
    chaos = Injector(rng, procs, lab, mnt)
    try:
        todo = specs(args.trials, args.seed)
        budgets = {s.name: s.budget.max_trials for s in todo}
        for spec in todo:
            submit(lab, spec)
        run_until_ended(lab, chaos, rng, args.faults, args.gap, time.monotonic() + args.timeout)
        wall = time.monotonic() - t0
        chaos.join()
        time.sleep(args.ttl + 1.0)  # late requeue events of the last stops
        with events.lock:
            lat, not_requeued = requeue_latencies(chaos.stops, events.requeued, chaos.blocked)
        first = list(chaos.log)  # the first phase's faults
        strict: dict[str, Any] = {}
        if args.strict_trials > 0:
            t1, before, sent = time.monotonic(), len(chaos.log), len(chaos.oversize)
            chaos.faults = dict(STRICT_FAULTS)
            spec = strict_spec(args.strict_trials, args.seed)
            budgets[spec.name] = args.strict_trials
            submit(lab, spec)
            if mnt is not None:  # the disk fills at least once while the strict experiment runs
                chaos.inject("disk_full")
            chaos.inject("oversize")  # and one oversize burst at least, with the orchestrator up
            n = len(chaos.threads) + 10 ** 6  # faults until the experiment ends
            run_until_ended(lab, chaos, rng, n, args.strict_gap, time.monotonic() + args.timeout)
            chaos.join()
            kinds_strict: dict[str, int] = {}
            for f in chaos.log[before:]:
                kinds_strict[f["kind"]] = kinds_strict.get(f["kind"], 0) + 1
            strict = {"trials": args.strict_trials, "max_attempts": 1, "wall_s": round(time.monotonic() - t1, 1),
                      "faults_by_kind": kinds_strict, "oversize_requests": len(chaos.oversize) - sent}
    finally:
        with contextlib.suppress(Exception):
            events.sub.undeclare()
        client.close()
        procs.close()
    checks = verify(data, budgets)
    faults = sorted(first, key=lambda f: f["t"])
    if strict:
        strict["checks"] = checks["experiments"].get("chaos-strict")
        strict["faults"] = sorted(chaos.log[len(first):], key=lambda f: f["t"])
    # a stop that overlapped a restart and saw no requeue before its SIGCONT + 1 s is a miss (its lease waited
    # out the restart grace); one that saw none and no restart caught a worker that had just finished its trial
    requeue = percentiles([x for x, _ in lat], args.ttl + 0.5, not_requeued["restart"])
    requeue_up = percentiles([x for x, blocked in lat if not blocked], args.ttl + 0.5)
    by_cause = {cause: percentiles([x for x, blocked in lat if blocked == want], args.ttl + 0.5,
                                   not_requeued["restart"] if cause == "restart" else 0)
                for cause, want in (("none", []), ("disk_full", ["disk_full"]), ("restart", ["restart"]),
                                    ("both", ["disk_full", "restart"]))}
    kinds: dict[str, int] = {}
    for f in faults:
        kinds[f["kind"]] = kinds.get(f["kind"], 0) + 1
    res: dict[str, Any] = {
        "benchmark": "chaos",
        "code_commit": commit(ROOT),
        "settings": {"faults": args.faults, "trials": args.trials, "seed": args.seed, "workers": args.workers,
                     "learners": args.learners, "lease_ttl_s": args.ttl, "data_dir_on_tmpfs": mnt is not None},
        "faults_injected": len(faults), "faults_by_kind": kinds, "wall_s": round(wall, 1),
        "checks": checks,
        "requeue_after_sigstop_s": requeue,
        "requeue_after_sigstop_requeued_only_s": percentiles([x for x, _ in lat], args.ttl + 0.5),
        # the stops during which the orchestrator was up and its disk had space, beside the figure over all stops
        # (a lease renewed until a restart gets the restart's grace: its worker may simply not have reconnected)
        "requeue_after_sigstop_orchestrator_able_s": requeue_up,
        "requeue_after_sigstop_by_what_held_the_orchestrator_s": by_cause,
        "requeues_after_sigstop": [{"s": round(x, 3), "during": blocked} for x, blocked in lat],
        "stops_without_a_requeue": not_requeued,
        "oversize": oversize_figures(chaos.oversize, chaos.blocked),
        "strict_phase": strict,
        "most_faults_at_once": most_at_once(faults),
        "faults": faults,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform(),
                    "load_avg_1min": {"before": round(load_before, 2), "after": round(os.getloadavg()[0], 2)}},
    }
    res["passed"] = bool(checks["all_done"] and checks["trials_lost"] == 0 and checks["trials_counted_twice"] == 0
                         and checks["files_check_exit_code"] == 0 and requeue_up["met"]
                         and len(faults) == args.faults and res["oversize"]["all_refused"])
    if mnt is not None:
        subprocess.run(["umount", "-l", str(mnt)], check=False)
    print(json.dumps(res, indent=2))
    args.results.parent.mkdir(parents=True, exist_ok=True)
    args.results.write_text(json.dumps(res, indent=2) + "\n")
    return 0 if res["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())

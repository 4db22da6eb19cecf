"""Several hosts on one machine: network namespaces joined by veth links, for multi-host tests (root only).

:class:`Hosts` makes one namespace per host and one veth pair per link, each link its own /30 in
``10.<net>.<k>.0`` (the test's own addresses, never routed anywhere else), runs processes inside a
host with ``ip netns exec``, cuts and restores links (``ip link set down/up``), and deletes everything
it made when it closes, also after a failed test. A link with delay and loss
(:meth:`Hosts.emulated_link`) is a TUN pair joined by the user-space relay of :mod:`benchmarks.netem`,
since this machine's kernel has no netem qdisc for ``tc netem``. Names carry a per-process tag so
that concurrent runs never collide.

Used by ``benchmarks/multihost.py`` and ``tests/integration/test_multihost.py`` alike; it lives with the
benchmarks because benchmarks import nothing from ``tests/``.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from orchestrator.security import certs
from orchestrator.security.acl import lab_acl, lab_identities
from schemas import keys

ROOT = Path(__file__).resolve().parents[1]
TTL = 2.0  # the orchestrator's lease TTL in the multi-host lab
PORT = 7448
_COUNTER = itertools.count()


def can_make_namespaces() -> bool:
    if os.geteuid() != 0:
        return False
    name = f"gplprobe{os.getpid() % 100000}"
    ok = subprocess.run(["ip", "netns", "add", name], capture_output=True).returncode == 0
    if ok:
        subprocess.run(["ip", "netns", "del", name], capture_output=True)
    return ok


def sh(*argv: str) -> None:
    r = subprocess.run(list(argv), capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)}: {r.stderr.strip()}")


@dataclass
class Link:
    a: str  # host names
    b: str
    a_if: str
    b_if: str
    a_ip: str
    b_ip: str


class Hosts:
    """Hosts (namespaces) and links; use as a context manager."""

    def __init__(self, log_dir: Path) -> None:
        self.tag = f"{os.getpid() % 10000}{next(_COUNTER)}"
        self.net = 100 + (os.getpid() + next(_COUNTER)) % 100  # 10.<net>.k.0/30 per link
        self.log_dir = log_dir
        log_dir.mkdir(parents=True, exist_ok=True)
        self.hosts: dict[str, str] = {}  # host -> namespace
        self.links: list[Link] = []
        self.procs: list[tuple[str, subprocess.Popen[bytes]]] = []

    def __enter__(self) -> Hosts:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def add_host(self, name: str) -> str:
        ns = f"gpl{self.tag}-{name}"
        sh("ip", "netns", "add", ns)
        self.hosts[name] = ns
        sh("ip", "-n", ns, "link", "set", "lo", "up")
        return ns

    def link(self, a: str, b: str) -> Link:
        a_if, b_if, a_ip, b_ip = self._next_link("g")
        sh("ip", "link", "add", a_if, "netns", self.hosts[a], "type", "veth", "peer", "name", b_if, "netns",
           self.hosts[b])
        for host, ifname, ip in ((a, a_if, a_ip), (b, b_if, b_ip)):
            sh("ip", "-n", self.hosts[host], "addr", "add", f"{ip}/30", "dev", ifname)
            sh("ip", "-n", self.hosts[host], "link", "set", ifname, "up")
        link = Link(a, b, a_if, b_if, a_ip, b_ip)
        self.links.append(link)
        return link

    def _next_link(self, kind: str) -> tuple[str, str, str, str]:
        """Interface names (``kind``: ``g`` veth, ``t`` TUN) and the /30 addresses of the next link."""
        k = len(self.links)
        return (f"{kind}{self.tag}{k}a"[:15], f"{kind}{self.tag}{k}b"[:15], f"10.{self.net}.{k}.1",
                f"10.{self.net}.{k}.2")

    def emulated_link(self, a: str, b: str, delay_s: float, loss: float, seed: int) -> Link:
        """A link whose packets wait ``delay_s`` each way and are dropped with probability ``loss`` each way
        (:mod:`benchmarks.netem`); addressed like :meth:`link`, cut and restored the same way."""
        a_if, b_if, a_ip, b_ip = self._next_link("t")
        out = open(self.log_dir / f"netem-{a}-{b}.log", "ab")  # noqa: SIM115 - lives as long as the relay
        p = subprocess.Popen([sys.executable, "-m", "benchmarks.netem", self.hosts[a], a_if, self.hosts[b], b_if,
                              str(delay_s), str(loss), str(seed)], cwd=ROOT, stdout=subprocess.PIPE,
                             stderr=out, start_new_session=True)
        self.procs.append((f"netem-{a}-{b}", p))
        assert p.stdout is not None
        line = p.stdout.readline().decode().strip()
        if line != "ready":
            raise RuntimeError(f"the link emulator did not start ({line!r}): {self.logs()}")
        for host, ifname, ip, peer in ((a, a_if, a_ip, b_ip), (b, b_if, b_ip, a_ip)):
            sh("ip", "-n", self.hosts[host], "addr", "add", ip, "peer", peer, "dev", ifname)
            sh("ip", "-n", self.hosts[host], "link", "set", ifname, "up")
        link = Link(a, b, a_if, b_if, a_ip, b_ip)
        self.links.append(link)
        return link

    def set_link(self, link: Link, up: bool) -> None:
        """Cut (``up=False``) or restore a link, on both ends."""
        for host, ifname in ((link.a, link.a_if), (link.b, link.b_if)):
            sh("ip", "-n", self.hosts[host], "link", "set", ifname, "up" if up else "down")

    def spawn(self, host: str, name: str, *argv: str, env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
        """``python -m argv...`` inside ``host``, logging to ``<log_dir>/<name>.log``."""
        out = open(self.log_dir / f"{name}.log", "ab")  # noqa: SIM115 - lives as long as the child
        full_env = dict(os.environ, PYTHONUNBUFFERED="1", GPLAB_LOG="INFO", **(env or {}))
        p = subprocess.Popen(["ip", "netns", "exec", self.hosts[host], sys.executable, "-m", *argv], cwd=ROOT,
                             stdout=out, stderr=subprocess.STDOUT, env=full_env, start_new_session=True)
        self.procs.append((name, p))
        return p

    def run(self, host: str, *argv: str, env: dict[str, str] | None = None,
            timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
        full_env = dict(os.environ, **(env or {}))
        return subprocess.run(["ip", "netns", "exec", self.hosts[host], sys.executable, "-m", *argv], cwd=ROOT,
                              capture_output=True, text=True, env=full_env, timeout=timeout)

    def logs(self) -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-3000:]}" for p in self.log_dir.glob("*.log"))

    def close(self) -> None:
        relays = [p for name, p in self.procs if name.startswith("netem-")]  # last: the others close over them
        for group in ([p for _, p in self.procs if p not in relays], relays):
            for p in group:
                if p.poll() is None:
                    os.killpg(p.pid, signal.SIGTERM)
            for p in group:
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait()
        for ns in self.hosts.values():  # deleting a namespace deletes its ends of the veth pairs
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        self.hosts.clear()


def tls(ca: Path, name: str, listen: bool, connect: bool) -> dict[str, Any]:
    d = ca.parent
    out: dict[str, Any] = {"root_ca_certificate": str(ca), "enable_mtls": True}
    if listen:
        out |= {"listen_private_key": str(d / f"{name}-key.pem"), "listen_certificate": str(d / f"{name}.pem")}
    if connect:
        out |= {"connect_private_key": str(d / f"{name}-key.pem"), "connect_certificate": str(d / f"{name}.pem")}
    return {"transport": {"link": {"tls": out}}}


class FiveHosts:
    """The five hosts, their certificates and configs, and the processes on them."""

    def __init__(self, tmp: Path, hosts: Hosts, worker_delay_s: float = 0.0, worker_loss: float = 0.0) -> None:
        """``worker_delay_s``, ``worker_loss``: the worker links delay and drop packets each way (netem.py)."""
        self.tmp, self.h = tmp, hosts
        for name in ("lab", "room", "w1", "w2", "user"):
            hosts.add_host(name)
        self.uplink = hosts.link("lab", "room")
        if worker_delay_s or worker_loss:
            self.w1_link = hosts.emulated_link("room", "w1", worker_delay_s, worker_loss, seed=3)
            self.w2_link = hosts.emulated_link("room", "w2", worker_delay_s, worker_loss, seed=5)
        else:
            self.w1_link = hosts.link("room", "w1")
            self.w2_link = hosts.link("room", "w2")
        self.user_link = hosts.link("lab", "user")
        d = tmp / "certs"
        certs.init_ca(d, "multihost")
        certs.issue(d, "orchestrator", "orchestrator", hosts=(self.uplink.a_ip, self.user_link.a_ip))
        certs.issue(d, "room", "router", hosts=(self.w1_link.a_ip, self.w2_link.a_ip))
        for name, role in (("w1", "worker"), ("w2", "worker"), ("alice", "user")):
            certs.issue(d, name, role)
        ca = d / "ca.pem"
        self.acl = tmp / "acl.json"  # deny by default; each host's identity gets what its role allows
        self.acl.write_text(json.dumps(lab_acl(keys.DEFAULT_LAB, lab_identities(d))))
        self.orch_ep = [f"tls/{self.uplink.a_ip}:{PORT}", f"tls/{self.user_link.a_ip}:{PORT}"]
        self.conf("orchestrator", {"listen": {"endpoints": ["tcp/127.0.0.1:7447", *self.orch_ep]},
                                   **tls(ca, "orchestrator", True, False)})
        room = [f"tls/{self.w1_link.a_ip}:{PORT}", f"tls/{self.w2_link.a_ip}:{PORT}"]
        self.conf("room", {"listen": {"endpoints": room},
                           "connect": {"endpoints": [self.orch_ep[0]]}, **tls(ca, "room", True, True)})
        for name in ("w1", "w2", "alice"):
            self.conf(name, tls(ca, name, False, True))
        self.db = tmp / "data" / "gplab.db"

    def conf(self, name: str, body: dict[str, Any]) -> Path:
        path = self.tmp / f"{name}.json5"
        path.write_text(json.dumps(body))
        return path

    def start(self, realtime: float = 1.0) -> None:
        h = self.h
        h.spawn("lab", "orchestrator", "orchestrator", "orchestrator", "--zenoh-config",
                str(self.tmp / "orchestrator.json5"), "--data-dir", str(self.tmp / "data"), "--lease-ttl", str(TTL),
                "--no-rerun", "--acl", str(self.acl))
        h.spawn("lab", "learner", "workers.learner", "--connect", "tcp/127.0.0.1:7447", "--id", "learner",
                "--data-dir", str(self.tmp / "rrd"))
        h.spawn("room", "router", "orchestrator", "router", "--zenoh-config", str(self.tmp / "room.json5"), "--acl",
                str(self.acl))
        for name, link in (("w1", self.w1_link), ("w2", self.w2_link)):
            self.worker(name, link, realtime)

    def worker(self, name: str, link: Link, realtime: float) -> None:
        self.h.spawn(name, name, "workers.sim", "--robot", "cartpole", "--connect", f"tls/{link.a_ip}:{PORT}", "--id",
                     name, "--realtime", str(realtime), "--data-dir", str(self.tmp / "rrd"),
                     env={"GPLAB_ZENOH_CONFIG": str(self.tmp / f"{name}.json5")})

    def user(self, *argv: str, timeout: float = 60.0, name: str = "alice") -> Any:
        """The CLI on the user's host, over mutual TLS to the orchestrator, as ``name`` (its certificate)."""
        return self.h.run("user", "orchestrator", *argv, "--connect", self.orch_ep[1], timeout=timeout,
                          env={"GPLAB_ZENOH_CONFIG": str(self.tmp / f"{name}.json5")})

    def newcomer(self, name: str) -> None:
        """A user certificate from the lab's CA issued after the access rules were written."""
        d = self.tmp / "certs"
        certs.issue(d, name, "user")
        self.conf(name, tls(d / "ca.pem", name, False, True))

    def submit(self, trials: int, duration: float = 1.0, batch: int = 2) -> str:
        spec = self.tmp / "spec.json"
        spec.write_text(json.dumps({
            "name": "multihost", "robot": {"name": "cartpole"}, "task": {"name": "balance", "duration_s": duration},
            "algorithm": {"kind": "random", "bounds": [[-20, 20]] * 4, "batch_size": batch},
            "budget": {"max_trials": trials}, "max_attempts": 5}))
        deadline = time.monotonic() + 60
        while True:  # the orchestrator, router and workers may still be starting
            r = self.user("submit", str(spec))
            if r.returncode == 0:
                return r.stdout.strip().split()[-1]
            if time.monotonic() > deadline:
                raise AssertionError(f"submit failed: {r.stdout} {r.stderr}\n{self.h.logs()}")
            time.sleep(0.5)

    def query(self, sql: str, *args: Any) -> list[tuple[Any, ...]]:
        with sqlite3.connect(f"file:{self.db}?mode=ro", uri=True, timeout=5) as db:
            return db.execute(sql, args).fetchall()

    def wait_done(self, exp: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            (state,), = self.query("SELECT state FROM experiments WHERE id=?", exp)
            if state != "running":
                assert state == "done", self.h.logs()
                return
            time.sleep(0.3)
        raise AssertionError(f"{exp} still running after {timeout} s\n{self.h.logs()}")

    def cut_w1_mid_trial(self, exp: str, timeout: float = 60.0) -> tuple[int, str, float]:
        """Cut ``w1``'s link while it holds a lease; the trial and lease it held at the cut, and the cut's time.

        The held lease is read after the cut (w1 can change nothing then): read before, w1 might have
        finished that trial and taken the next one in between.
        """
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.query("SELECT 1 FROM jobs WHERE experiment_id=? AND kind='rollout' AND state='leased' AND "
                          "worker_id='w1'", exp):
                time.sleep(0.3)  # into the trial
                self.h.set_link(self.w1_link, up=False)
                cut = time.monotonic()
                held = self.query("SELECT trial_idx, lease_id FROM jobs WHERE experiment_id=? AND kind='rollout' AND "
                                  "state='leased' AND worker_id='w1'", exp)
                if held:
                    return int(held[0][0]), str(held[0][1]), cut
                self.h.set_link(self.w1_link, up=True)  # between two jobs: try again
                time.sleep(1.0)
            time.sleep(0.05)
        raise AssertionError(f"w1 never held a lease\n{self.h.logs()}")

    def counted_once(self, exp: str, trials: int) -> None:
        done = self.query("SELECT trial_idx, COUNT(*) FROM jobs WHERE experiment_id=? AND kind='rollout'"
                          " AND state='done' GROUP BY trial_idx", exp)
        assert sorted(done) == [(k, 1) for k in range(trials)], done

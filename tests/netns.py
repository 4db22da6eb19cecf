"""Several hosts on one machine: network namespaces joined by veth links, for multi-host tests (root only).

:class:`Hosts` makes one namespace per host and one veth pair per link, each link its own /30 in
``10.<net>.<k>.0`` (the test's own addresses, never routed anywhere else), runs processes inside a
host with ``ip netns exec``, cuts and restores links (``ip link set down/up``), and deletes everything
it made when it closes, also after a failed test. (``tc netem`` delay and loss are not here: this
machine's kernel has no netem qdisc.) Names carry
a per-process tag so that concurrent runs never collide.
"""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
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
        k = len(self.links)
        a_if, b_if = f"g{self.tag}{k}a"[:15], f"g{self.tag}{k}b"[:15]
        a_ip, b_ip = f"10.{self.net}.{k}.1", f"10.{self.net}.{k}.2"
        sh("ip", "link", "add", a_if, "netns", self.hosts[a], "type", "veth", "peer", "name", b_if, "netns",
           self.hosts[b])
        for host, ifname, ip in ((a, a_if, a_ip), (b, b_if, b_ip)):
            sh("ip", "-n", self.hosts[host], "addr", "add", f"{ip}/30", "dev", ifname)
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
        for _, p in self.procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for _, p in self.procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        for ns in self.hosts.values():  # deleting a namespace deletes its ends of the veth pairs
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        self.hosts.clear()

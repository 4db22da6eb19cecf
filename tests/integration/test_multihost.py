"""Across hosts for real: network namespaces as hosts, veth links, mutual TLS with one certificate per host.

Hosts: ``lab`` (orchestrator and a learner), ``room`` (``gplab router``), ``w1`` and ``w2`` (a cart-pole
worker each, behind the router), ``user`` (the CLI). Every link between hosts is mutual TLS with that
host's own certificate from ``gplab certs``. Root only (namespaces); where they cannot be made these
tests say so and do not run.
"""

from __future__ import annotations

import json
import sqlite3
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from orchestrator.security import certs
from tests.netns import Hosts, Link, can_make_namespaces

pytestmark = [pytest.mark.integration,
              pytest.mark.skipif(not can_make_namespaces(), reason="needs root to make network namespaces")]

TTL = 2.0
PORT = 7448


def tls(ca: Path, name: str, listen: bool, connect: bool) -> dict[str, Any]:
    d = ca.parent
    out: dict[str, Any] = {"root_ca_certificate": str(ca), "enable_mtls": True}
    if listen:
        out |= {"listen_private_key": str(d / f"{name}-key.pem"), "listen_certificate": str(d / f"{name}.pem")}
    if connect:
        out |= {"connect_private_key": str(d / f"{name}-key.pem"), "connect_certificate": str(d / f"{name}.pem")}
    return {"transport": {"link": {"tls": out}}}


class Lab:
    """The five hosts, their certificates and configs, and the processes on them."""

    def __init__(self, tmp: Path, hosts: Hosts) -> None:
        self.tmp, self.h = tmp, hosts
        for name in ("lab", "room", "w1", "w2", "user"):
            hosts.add_host(name)
        self.uplink = hosts.link("lab", "room")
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
                "--no-rerun")
        h.spawn("lab", "learner", "workers.learner", "--connect", "tcp/127.0.0.1:7447", "--id", "learner",
                "--data-dir", str(self.tmp / "rrd"))
        h.spawn("room", "router", "orchestrator", "router", "--zenoh-config", str(self.tmp / "room.json5"))
        for name, link in (("w1", self.w1_link), ("w2", self.w2_link)):
            self.worker(name, link, realtime)

    def worker(self, name: str, link: Link, realtime: float) -> None:
        self.h.spawn(name, name, "workers.sim", "--robot", "cartpole", "--connect", f"tls/{link.a_ip}:{PORT}", "--id",
                     name, "--realtime", str(realtime), "--data-dir", str(self.tmp / "rrd"),
                     env={"GPLAB_ZENOH_CONFIG": str(self.tmp / f"{name}.json5")})

    def user(self, *argv: str, timeout: float = 60.0) -> Any:
        """The CLI on the user's host, over mutual TLS to the orchestrator."""
        return self.h.run("user", "orchestrator", *argv, "--connect", self.orch_ep[1], timeout=timeout,
                          env={"GPLAB_ZENOH_CONFIG": str(self.tmp / "alice.json5")})

    def submit(self, trials: int, duration: float = 1.0) -> str:
        spec = self.tmp / "spec.json"
        spec.write_text(json.dumps({
            "name": "multihost", "robot": {"name": "cartpole"}, "task": {"name": "balance", "duration_s": duration},
            "algorithm": {"kind": "random", "bounds": [[-20, 20]] * 4, "batch_size": 2},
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

    def counted_once(self, exp: str, trials: int) -> None:
        done = self.query("SELECT trial_idx, COUNT(*) FROM jobs WHERE experiment_id=? AND kind='rollout'"
                          " AND state='done' GROUP BY trial_idx", exp)
        assert sorted(done) == [(k, 1) for k in range(trials)], done


@pytest.fixture
def lab(tmp_path: Path) -> Iterator[Lab]:
    with Hosts(tmp_path / "logs") as hosts:
        yield Lab(tmp_path, hosts)


def test_an_experiment_across_hosts_and_a_cut_worker_link(lab: Lab) -> None:
    lab.start(realtime=1.0)
    exp = lab.submit(trials=6, duration=2.0)
    # wait for w1 to hold a lease, then cut its link in the middle of the trial
    deadline = time.monotonic() + 60
    while not (held := lab.query("SELECT trial_idx, lease_id FROM jobs WHERE experiment_id=? AND kind='rollout' AND "
                                 "state='leased' AND worker_id='w1'", exp)):
        assert time.monotonic() < deadline, lab.h.logs()
        time.sleep(0.05)
    (trial, lease), = held
    time.sleep(0.5)
    lab.h.set_link(lab.w1_link, up=False)
    cut = time.monotonic()
    while not lab.query("SELECT 1 FROM jobs WHERE experiment_id=? AND trial_idx=? AND worker_id='w2' AND "
                        "state IN ('leased', 'done')", exp, trial):
        assert time.monotonic() - cut < 30, lab.h.logs()
        time.sleep(0.05)
    moved = time.monotonic() - cut
    assert moved <= TTL + 1.0, f"trial {trial} reached w2 {moved:.2f} s after the cut"
    while not lab.query("SELECT 1 FROM jobs WHERE experiment_id=? AND trial_idx=? AND worker_id='w2' AND state='done'",
                        exp, trial):
        assert time.monotonic() - cut < 30, lab.h.logs()
        time.sleep(0.1)
    lab.h.set_link(lab.w1_link, up=True)  # w1's late completion (or renewal) of the old lease must be refused
    w1_log = lab.tmp / "logs" / "w1.log"
    deadline = time.monotonic() + 45
    while not any(f"lease {lease} refused" in line or f"lease {lease} is no longer ours" in line
                  for line in w1_log.read_text(errors="replace").splitlines()):
        assert time.monotonic() < deadline, lab.h.logs()
        time.sleep(0.2)
    lab.wait_done(exp, timeout=120)
    lab.counted_once(exp, 6)
    (who,), = lab.query("SELECT worker_id FROM jobs WHERE experiment_id=? AND trial_idx=? AND state='done'", exp, trial)
    assert who == "w2"
    # the user's host reads the result over its own TLS link
    r = lab.user("status", exp, "--json")
    assert r.returncode == 0 and json.loads(r.stdout)[0]["state"] == "done", r.stderr


def test_the_router_host_cut_off_for_10_s(lab: Lab) -> None:
    """The room's uplink goes down for 10 s mid-experiment: the leases of the room's workers expire and are
    requeued; when the link returns, router and workers reconnect by themselves and the experiment
    completes with every trial counted once."""
    lab.start(realtime=1.0)
    exp = lab.submit(trials=8)
    deadline = time.monotonic() + 60
    while lab.query("SELECT COUNT(*) FROM trials WHERE experiment_id=? AND state='done'", exp)[0][0] < 2:
        assert time.monotonic() < deadline, lab.h.logs()
        time.sleep(0.1)
    lab.h.set_link(lab.uplink, up=False)
    time.sleep(10.0)
    done_while_cut = lab.query("SELECT COUNT(*) FROM trials WHERE experiment_id=? AND state='done'", exp)[0][0]
    lab.h.set_link(lab.uplink, up=True)
    lab.wait_done(exp, timeout=120)
    lab.counted_once(exp, 8)
    assert done_while_cut < 8  # the cut really held the experiment up

"""Across hosts for real: network namespaces as hosts, veth links, mutual TLS with one certificate per host.

Hosts: ``lab`` (orchestrator and a learner), ``room`` (``gplab router``), ``w1`` and ``w2`` (a cart-pole
worker each, behind the router), ``user`` (the CLI). Every link between hosts is mutual TLS with that
host's own certificate from ``gplab certs``. Root only (namespaces); where they cannot be made these
tests say so and do not run.
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from benchmarks.netns import TTL, FiveHosts, Hosts, can_make_namespaces

pytestmark = [pytest.mark.integration,
              pytest.mark.skipif(not can_make_namespaces(), reason="needs root to make network namespaces")]


@pytest.fixture
def lab(tmp_path: Path) -> Iterator[FiveHosts]:
    with Hosts(tmp_path / "logs") as hosts:
        yield FiveHosts(tmp_path, hosts)


def test_an_experiment_across_hosts_and_a_cut_worker_link(lab: FiveHosts) -> None:
    lab.start(realtime=1.0)
    exp = lab.submit(trials=6, duration=2.0)
    # wait for w1 to hold a lease, then cut its link in the middle of the trial
    trial, lease, cut = lab.cut_w1_mid_trial(exp)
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
    # the rules deny by default: a certificate of the lab's CA issued after they were written may do nothing
    lab.newcomer("mallory")
    r = lab.user("status", exp, name="mallory")
    assert r.returncode == 3 and "nothing serves it for this caller" in r.stderr, (r.stdout, r.stderr)


def test_the_router_host_cut_off_for_10_s(lab: FiveHosts) -> None:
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


def test_delay_and_loss_on_the_worker_links(tmp_path: Path) -> None:
    """100 ms each way and 2 % loss each way on both worker links (a TUN pair and a relay per link, since the
    kernel has no netem): the experiment completes, every trial counted once."""
    with Hosts(tmp_path / "logs") as hosts:
        lab = FiveHosts(tmp_path, hosts, worker_delay_s=0.1, worker_loss=0.02)
        lab.start(realtime=1.0)
        exp = lab.submit(trials=10, duration=2.0)
        lab.wait_done(exp, timeout=180)
        lab.counted_once(exp, 10)
        workers = {w for (w,) in lab.query("SELECT DISTINCT worker_id FROM trials WHERE experiment_id=?", exp)}
        assert workers <= {"w1", "w2"} and workers, workers
    for name in ("netem-room-w1", "netem-room-w2"):  # the relays ended with the hosts, and said what they did
        relayed, dropped = (int(x) for x in re.findall(
            r"relayed (\d+) packets, dropped (\d+)", (tmp_path / "logs" / f"{name}.log").read_text())[-1])
        # seeds 3 and 5 drop packet 7 and packet 17 of a link: every link that carried a trial lost packets
        assert relayed > 50 and 0 < dropped < 0.08 * (relayed + dropped), (name, relayed, dropped)

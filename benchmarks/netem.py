"""A link with delay and loss between two network namespaces, in user space (what ``tc netem`` would do).

This machine's kernel has no netem qdisc, so a link that must delay and drop packets is a pair of TUN
devices, one in each host's namespace, joined by this relay: every IP packet one side sends is read
from its TUN device, dropped with probability ``loss`` (a seeded generator), and otherwise written to
the other side's device ``delay`` seconds later, in order. Both directions are treated alike, so the
round trip is ``2 * delay``. TCP above it sees real loss (retransmissions) and real latency.

Run by :meth:`benchmarks.netns.Hosts.emulated_link` as ``python -m benchmarks.netem NS_A IF_A NS_B IF_B DELAY
LOSS SEED``: it makes both devices (entering each namespace with ``setns``), prints ``ready``, and
relays until it is terminated; the devices go away with it. It prints how many packets it relayed and
dropped when it ends.
"""

from __future__ import annotations

import ctypes
import fcntl
import heapq
import os
import random
import select
import signal
import struct
import sys
import time

TUNSETIFF = 0x400454CA
IFF_TUN = 0x0001
IFF_NO_PI = 0x1000
CLONE_NEWNET = 0x40000000
MTU = 1500


def enter(namespace: str) -> None:
    """Move this (single-threaded) process into the network namespace ``namespace`` (``ip netns`` name)."""
    libc = ctypes.CDLL(None, use_errno=True)
    fd = os.open(f"/var/run/netns/{namespace}", os.O_RDONLY)
    try:
        if libc.setns(fd, CLONE_NEWNET) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"setns into {namespace}: {os.strerror(err)}")
    finally:
        os.close(fd)


def tun(name: str) -> int:
    """A TUN device ``name`` (raw IP packets, no header) in the current namespace; its file descriptor."""
    fd = os.open("/dev/net/tun", os.O_RDWR | os.O_NONBLOCK)
    fcntl.ioctl(fd, TUNSETIFF, struct.pack("16sH", name.encode(), IFF_TUN | IFF_NO_PI))
    return fd


def relay(fd_a: int, fd_b: int, delay: float, loss: float, rng: random.Random, stop: list[bool]) -> tuple[int, int]:
    """Carry packets both ways until ``stop[0]``; returns (relayed, dropped)."""
    other = {fd_a: fd_b, fd_b: fd_a}
    due: list[tuple[float, int, int, bytes]] = []  # (time, order, destination, packet)
    order = relayed = dropped = 0
    while not stop[0]:
        now = time.monotonic()
        while due and due[0][0] <= now:
            _, _, dst, pkt = heapq.heappop(due)
            try:
                os.write(dst, pkt)
                relayed += 1
            except OSError:  # the device is down (a cut link): the packet is lost, as on a wire
                dropped += 1
        wait = max(0.0, due[0][0] - now) if due else 0.5
        try:
            readable, _, _ = select.select([fd_a, fd_b], [], [], wait)
        except InterruptedError:
            continue
        for fd in readable:
            for _ in range(64):  # drain what is there, in bounded bites
                try:
                    pkt = os.read(fd, MTU + 64)
                except (BlockingIOError, OSError):
                    break
                if rng.random() < loss:
                    dropped += 1
                    continue
                order += 1
                heapq.heappush(due, (time.monotonic() + delay, order, other[fd], pkt))
    return relayed, dropped


def main(argv: list[str]) -> int:
    ns_a, if_a, ns_b, if_b = argv[:4]
    delay, loss, seed = float(argv[4]), float(argv[5]), int(argv[6])
    enter(ns_a)
    fd_a = tun(if_a)
    enter(ns_b)
    fd_b = tun(if_b)
    stop = [False]

    def on_term(*_: object) -> None:
        stop[0] = True

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, on_term)
    print("ready", flush=True)
    relayed, dropped = relay(fd_a, fd_b, delay, loss, random.Random(seed), stop)
    print(f"relayed {relayed} packets, dropped {dropped} ({dropped / max(1, relayed + dropped):.1%})",
          file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

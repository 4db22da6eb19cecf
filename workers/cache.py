"""The one fetch-once cache of a worker process: trial records, parsed trajectories, model artifacts.

Where it sits: between a worker and the orchestrator's stored artifacts (steps 4 and 5 of the loop).
What the orchestrator stores is final once committed — a finished trial's record and MCAP file, a
model artifact named by its sha256 — so a process fetches each one once and keeps it, the least
recently used dropped beyond a bound. The learner keeps each experiment's trial records
(:class:`workers.learner.service.TrialHistory`) and the parsed trajectories of its trial files
(:func:`workers.learner.strategies.dynamics.trajectory`); the sim worker keeps the model artifacts its
GP-MPC trials plan with (:func:`workers.sim.service.rollout_handler`).
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from typing import Generic, TypeVar

K = TypeVar("K")
V = TypeVar("V")


class ArtifactCache(Generic[K, V]):
    """Values by key, each loaded once, at most ``size`` kept (least recently used dropped).

    Args:
        size: Values kept.

    Attributes:
        fetches: How many times a value was loaded (a miss).
    """

    def __init__(self, size: int) -> None:
        self.size = size
        self._items: OrderedDict[K, V] = OrderedDict()
        self.fetches = 0

    def __len__(self) -> int:
        return len(self._items)

    def __contains__(self, key: object) -> bool:
        return key in self._items

    def get(self, key: K, load: Callable[[], V]) -> V:
        """The value of ``key``: kept, else ``load()`` (called once, then kept)."""
        if key in self._items:
            self._items.move_to_end(key)
            return self._items[key]
        value = load()
        self.fetches += 1
        self.put(key, value)
        return value

    def pop(self, key: K) -> V | None:
        """Take ``key``'s value out (``None`` when not kept), e.g. to extend it and :meth:`put` it back."""
        return self._items.pop(key, None)

    def put(self, key: K, value: V) -> None:
        """Keep ``value`` as the most recently used; drop the least recently used beyond :attr:`size`."""
        self._items[key] = value
        self._items.move_to_end(key)
        while len(self._items) > self.size:
            self._items.popitem(last=False)

    def clear(self) -> None:
        """Forget everything."""
        self._items.clear()

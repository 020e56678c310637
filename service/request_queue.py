"""The request intake of one camera: a fair share of the queue per client.

* One FIFO per client, served round-robin: a client that keeps many queries in flight
  delays each other client by at most one of its own requests per turn.
* Max-min sharing of the ``capacity`` slots (requests in flight: queued or being
  processed). A client alone may use them all; when the queue is full and a client
  holding fewer requests than another asks, the other's newest request that is not yet
  being detected gives up its slot (answered ``busy``) and the newcomer takes it. So
  one greedy client cannot keep the others out: it keeps what they leave free.

A client is what :attr:`~spherefast_service.pipeline.Job.client` says: the querier's Zenoh
session id when the query carries source info (docs/wire-format.md, "Clients"), else
``""``, one share for every client that does not say who it is. Not thread-safe: the
pipeline's lock guards it.
"""

from __future__ import annotations

import collections
from collections.abc import Hashable, Iterator
from typing import Any


class FairRequestQueue:
    """Requests waiting for one camera, one FIFO per client, taken round-robin.

    Args:
        capacity: requests in flight (queued or being processed), all clients together.

    Example:
        >>> q = FairRequestQueue(capacity=3)
        >>> [q.admit(c, item) for c, item in [("a", 1), ("a", 2), ("a", 3), ("b", 4)]]
        [True, True, True, False]
        >>> list(q.heavier_than("b")), q.remove_newest("a"), q.admit("b", 4)
        (['a'], 3, True)
        >>> [q.pop()[1] for _ in range(3)]
        [1, 4, 2]
    """

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1, got {capacity}")
        self.capacity = capacity
        self._waiting: collections.OrderedDict[Hashable, collections.deque[Any]] = (
            collections.OrderedDict()
        )
        self._in_flight: collections.Counter[Hashable] = collections.Counter()
        self._total = 0
        self._queued = 0

    def admit(self, client: Hashable, item: Any) -> bool:
        """Queue ``item`` for ``client`` if a slot is free (False: the queue is full)."""
        if self._total >= self.capacity:
            return False
        self._in_flight[client] += 1
        self._total += 1
        self._queued += 1
        self._waiting.setdefault(client, collections.deque()).append(item)
        return True

    def pop(self) -> tuple[Hashable, Any]:
        """``(client, item)``: the oldest item of the next client in turn (it stays in
        flight until :meth:`release`).

        Raises:
            IndexError: nothing is queued.
        """
        if not self._waiting:
            raise IndexError("no request is queued")
        client, items = next(iter(self._waiting.items()))
        item = items.popleft()
        if items:
            self._waiting.move_to_end(client)  # its next one waits for the others' turn
        else:
            del self._waiting[client]
        self._queued -= 1
        return client, item

    def release(self, client: Hashable) -> None:
        """A request of ``client`` is answered (or given up): its slot is free."""
        self._in_flight[client] -= 1
        self._total -= 1
        if self._in_flight[client] <= 0:
            del self._in_flight[client]

    def heavier_than(self, client: Hashable) -> Iterator[Hashable]:
        """Clients that would still hold at least as many requests as ``client`` after
        one of theirs went to it (two more than it now), the heaviest first."""
        mine = self._in_flight[client]
        for other, held in self._in_flight.most_common():
            if held < mine + 2:
                return
            if other != client:
                yield other

    def remove_newest(self, client: Hashable) -> Any:
        """Take back ``client``'s newest queued item and free its slot; None if it has
        none queued (every one is already being processed)."""
        items = self._waiting.get(client)
        if not items:
            return None
        item = items.pop()
        if not items:
            del self._waiting[client]
        self._queued -= 1
        self.release(client)
        return item

    def __len__(self) -> int:
        """Requests queued (not yet taken by :meth:`pop`)."""
        return self._queued

    @property
    def in_flight(self) -> int:
        """Requests queued or being processed, all clients together."""
        return self._total

    @property
    def clients(self) -> int:
        """Clients with a request in flight."""
        return len(self._in_flight)

"""Replica sets: which instances serve a camera now, which one gets a request, failover,
and which one processes a stream frame.

Several instances may serve one camera id when their detector settings are identical
(the node checks that at start). This module holds the logic that spreads the work over
them, independent of the wire: it is fed liveliness events ``(camera, instance, alive)``
and calls back into the caller for the request itself.

* :class:`ReplicaSet` follows the live replicas of every camera (join and leave events,
  from the per-camera liveliness tokens) and tells a waiting request when its replica
  leaves.
* :class:`Dispatcher` sends one request to exactly one live replica at a time, chosen
  least-in-flight first with round-robin among equals (so with two replicas each gets half
  of a client's requests), and retries on another replica when the one asked dies, says
  ``busy`` or ``shutting_down``, or does not answer within its share of the caller's
  timeout. Attempts are sequential, and a reply to an abandoned attempt is never read: the
  caller gets exactly one answer or one error, never two.
* :class:`StreamPartition` decides which stream frames a replica processes: frame ``k``
  belongs to member ``k mod n`` of the sorted member set (the live replicas plus this
  one), so each frame is processed by one replica.

Membership changes are seen by each instance when its liveliness subscriber hears of them:
at once on the instance's own host, a router hop (about half a round trip) further away.
Until every replica has seen a change, the views differ, and the stream partition says so:

* a replica **joining** counts itself at once, the others from when they see its token: for
  that moment a frame it owns may be processed twice (by it and by its previous owner);
* a replica **leaving** (stopped, killed, its host cut off) owns its share until the others
  see its token go: the frames of that share published meanwhile are processed by nobody,
  like the frames it held when it died. A stopped or killed process's token goes within a
  round trip; a host cut off from the network is noticed only when its Zenoh session's
  lease expires (``transport/link/tx/lease``, 10 s by default).

Requests are not affected by either window: a request to a replica that has just left ends
in no reply or a closed query, and is retried on another (see :class:`Dispatcher`).

Example:
    >>> replicas = ReplicaSet()
    >>> replicas.update("front", "gpu1", True); replicas.update("front", "gpu0", True)
    >>> replicas.live("front")
    ('gpu0', 'gpu1')
    >>> [StreamPartition(replicas, "front", "gpu0").owns(k) for k in range(4)]
    [True, False, True, False]
"""

from __future__ import annotations

import collections
import random
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Generic, TypeVar

T = TypeVar("T")

#: Why an attempt on one replica ended without an answer (:class:`ReplicaUnavailable`).
REASONS = ("gone", "no_reply", "timeout", "busy", "shutting_down")


class ReplicaUnavailable(Exception):
    """An attempt on one replica ended without an answer; the request may go elsewhere.

    Raised by the attempt function given to :meth:`Dispatcher.call`.

    Attributes:
        instance: the replica asked.
        reason: one of :data:`REASONS`: ``gone`` (its token went while waiting),
            ``no_reply`` (the query ended with no reply: it died, or was not routed),
            ``timeout`` (no answer within the attempt's share of the timeout), ``busy`` /
            ``shutting_down`` (its error reply).
        detail: the replica's own message, if it sent one.
    """

    def __init__(self, instance: str, reason: str, detail: str = "") -> None:
        if reason not in REASONS:
            raise ValueError(f"reason must be one of {REASONS}, got {reason!r}")
        super().__init__(f"replica {instance!r}: {reason}" + (f" ({detail})" if detail else ""))
        self.instance, self.reason, self.detail = instance, reason, detail


class DispatchTimeout(TimeoutError):
    """No replica answered within the caller's timeout.

    Attributes:
        camera: the camera asked.
        timeout: the caller's timeout, seconds.
        attempts: ``(instance, reason)`` for each attempt, in order (empty: no live replica
            was there to ask).
    """

    def __init__(self, camera: str, timeout: float, attempts: Sequence[tuple[str, str]]) -> None:
        tried = ", ".join(f"{i} ({r})" for i, r in attempts) or "no live replica to ask"
        super().__init__(f"camera {camera!r}: no replica answered within {timeout:g} s; {tried}")
        self.camera, self.timeout, self.attempts = camera, timeout, list(attempts)

    @property
    def last_reason(self) -> str | None:
        """The reason the last attempt ended, or None if there was none."""
        return self.attempts[-1][1] if self.attempts else None


class ReplicaSet:
    """The live replicas of every camera, kept from liveliness events.

    Thread-safe: events come from a Zenoh thread, questions from the callers' threads.
    """

    def __init__(self) -> None:
        self._live: dict[str, set[str]] = collections.defaultdict(set)
        self._watchers: dict[tuple[str, str], set[threading.Event]] = collections.defaultdict(set)
        self._cond = threading.Condition()

    def update(self, camera: str, instance: str, alive: bool) -> None:
        """``instance`` now serves ``camera`` (``alive``) or no longer does."""
        with self._cond:
            if alive:
                self._live[camera].add(instance)
            else:
                self._live[camera].discard(instance)
                for event in self._watchers.pop((camera, instance), ()):
                    event.set()
            self._cond.notify_all()

    def on_liveliness(self, parsed: tuple[str, str] | None, alive: bool) -> None:
        """Feed one liveliness sample, already parsed into ``(camera, instance)`` (None,
        for a token that is not a camera's, is ignored)."""
        if parsed is not None:
            self.update(parsed[0], parsed[1], alive)

    def live(self, camera: str) -> tuple[str, ...]:
        """The instances serving ``camera`` now, sorted by name."""
        with self._cond:
            return tuple(sorted(self._live.get(camera, ())))

    def cameras(self) -> dict[str, tuple[str, ...]]:
        """Every camera with at least one live replica: ``{camera: sorted instances}``."""
        with self._cond:
            return {c: tuple(sorted(who)) for c, who in sorted(self._live.items()) if who}

    def wait_live(self, camera: str, timeout: float) -> bool:
        """Wait up to ``timeout`` seconds for ``camera`` to have a live replica."""
        with self._cond:
            return self._cond.wait_for(lambda: bool(self._live.get(camera)), max(0.0, timeout))

    def watch(self, camera: str, instance: str) -> threading.Event:
        """An event set when ``instance`` stops serving ``camera`` (already set if it does
        not serve it now). Release it with :meth:`unwatch`."""
        event = threading.Event()
        with self._cond:
            if instance in self._live.get(camera, ()):
                self._watchers[(camera, instance)].add(event)
            else:
                event.set()
        return event

    def unwatch(self, camera: str, instance: str, event: threading.Event) -> None:
        with self._cond:
            watchers = self._watchers.get((camera, instance))
            if watchers is not None:
                watchers.discard(event)
                if not watchers:
                    del self._watchers[(camera, instance)]


@dataclass(frozen=True)
class AttemptPolicy:
    """How much of the caller's timeout one replica gets before the request moves on.

    With another live replica not yet tried, an attempt may take ``share`` of the time
    left, and no more than ``latency_factor`` times the camera's recent answer time (an
    exponential average of this dispatcher's answered attempts), but at least
    ``min_attempt_s`` (never more than is left); the last candidate gets all of it. A
    replica that dies is noticed sooner, by its token (``gone``) or by the query ending
    without a reply (``no_reply``); this bound is for a replica that hangs or is cut off
    without a word, whose token stays up until its Zenoh lease expires.

    A replica whose attempt ended in ``timeout`` or ``no_reply`` while its token is still
    up (a hung process, a host cut off whose lease has not expired yet) is *suspect* for
    ``suspect_s``: other replicas are preferred for new requests meanwhile, so each does
    not lose its first share of the timeout to it.

    Attributes:
        share: fraction of the remaining time, in (0, 1].
        min_attempt_s: seconds; keeps a short timeout from being cut into slices too thin
            for one detection, and a slow answer (a TCP repair, a busy host) from being
            asked of another replica too (which costs a second detection).
        suspect_s: seconds a replica that did not answer is asked only when no other is
            left: Zenoh's default lease (10 s), after which a replica cut off without a
            word has lost its token.
        latency_factor: how many recent answer times an attempt may wait while another
            replica could answer (0: no such bound, ``share`` alone).
    """

    share: float = 0.5
    min_attempt_s: float = 1.0
    suspect_s: float = 10.0
    latency_factor: float = 4.0

    def __post_init__(self) -> None:
        if not 0.0 < self.share <= 1.0:
            raise ValueError(f"share must be in (0, 1], got {self.share}")
        if self.min_attempt_s <= 0:
            raise ValueError(f"min_attempt_s must be > 0, got {self.min_attempt_s}")
        if self.suspect_s < 0:
            raise ValueError(f"suspect_s must be >= 0, got {self.suspect_s}")
        if self.latency_factor < 0:
            raise ValueError(f"latency_factor must be >= 0, got {self.latency_factor}")

    def budget(self, remaining: float, others_left: bool, recent_s: float | None = None) -> float:
        """Seconds for the next attempt, of ``remaining``; ``recent_s``: the recent answer
        time (None: none known yet)."""
        if not others_left:
            return remaining
        limit = remaining * self.share
        if recent_s is not None and self.latency_factor > 0:
            limit = min(limit, self.latency_factor * recent_s)
        return min(remaining, max(self.min_attempt_s, limit))


#: ``attempt(instance, deadline, gone)``: ask ``instance``; ``deadline`` is on the
#: dispatcher's clock; ``gone`` is set when the instance leaves. Returns the answer, or
#: raises :class:`ReplicaUnavailable` (retry elsewhere) or any other exception (final).
Attempt = Callable[[str, float, threading.Event], T]


class Dispatcher(Generic[T]):
    """Send each request to one live replica, spread the load, fail over.

    Args:
        replicas: the live replica set.
        backoff: a factory of pauses, called once per request; each call of what it
            returns gives the next pause in seconds (``spherefast_service.client.Backoff``'s
            ``next``). Used when every live replica has refused the request.
        policy: each attempt's share of the timeout.
        clock, sleep: injectable for tests (``time.monotonic``, ``time.sleep``).
        rng: picks where each client's round robin starts, so that clients started at
            the same moment do not all ask the same replica first.

    The choice is *least in flight* (this dispatcher's requests waiting on each replica),
    ties broken round-robin: a client with one request at a time alternates between two
    replicas, so each gets half; several threads of one client spread over them.
    """

    def __init__(
        self,
        replicas: ReplicaSet,
        *,
        backoff: Callable[[], Callable[[], float]],
        policy: AttemptPolicy | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        rng: random.Random | None = None,
    ) -> None:
        self.replicas = replicas
        self.policy = policy or AttemptPolicy()
        self._backoff = backoff
        self._clock, self._sleep = clock, sleep
        self._lock = threading.Lock()
        self._in_flight: collections.Counter[str] = collections.Counter()
        self._suspect: dict[str, float] = {}  # instance -> until when (clock)
        self._recent: dict[str, float] = {}  # camera -> average answer time, seconds
        self._turn = (rng or random.Random()).randrange(1 << 16)
        #: Per instance: ``sent``, ``answered`` and one count per :data:`REASONS` entry.
        self.counts: dict[str, collections.Counter[str]] = collections.defaultdict(
            collections.Counter
        )

    def pick(self, candidates: Sequence[str]) -> str:
        """The candidate with the fewest requests in flight, round-robin among equals;
        suspects (see :class:`AttemptPolicy`) only when every candidate is one."""
        now = self._clock()
        with self._lock:
            trusted = [c for c in candidates if self._suspect.get(c, -1.0) <= now]
            pool = sorted(trusted or candidates)
            fewest = min(self._in_flight[c] for c in pool)
            tied = [c for c in pool if self._in_flight[c] == fewest]
            if len(tied) > 1:
                self._turn += 1
            return tied[self._turn % len(tied)]

    def in_flight(self) -> dict[str, int]:
        with self._lock:
            return {k: v for k, v in self._in_flight.items() if v}

    def call(self, camera: str, attempt: Attempt[T], *, timeout: float) -> T:
        """Ask one live replica of ``camera`` after another until one answers.

        A replica that ended an attempt without an answer is not asked again for this
        request while another live one has not been tried; when every live replica has
        refused, the request pauses (``backoff``) and starts over with all of them. With
        no live replica it waits for one to join, until the timeout.

        Raises:
            DispatchTimeout: the timeout passed without an answer.
            Exception: whatever ``attempt`` raised that is not :class:`ReplicaUnavailable`
                (an error reply that retrying cannot cure), at once.
        """
        deadline = self._clock() + timeout
        pause = self._backoff()
        attempts: list[tuple[str, str]] = []
        tried: set[str] = set()
        while True:
            remaining = deadline - self._clock()
            if remaining <= 0:
                raise DispatchTimeout(camera, timeout, attempts)
            live = self.replicas.live(camera)
            fresh = [r for r in live if r not in tried]
            if not live:
                if not self.replicas.wait_live(camera, remaining):
                    raise DispatchTimeout(camera, timeout, attempts)
                continue
            if not fresh:  # every live one refused or failed this request: pause, start over
                self._sleep(min(pause(), max(0.0, deadline - self._clock())))
                tried.clear()
                continue
            instance = self.pick(fresh)
            with self._lock:
                recent = self._recent.get(camera)
            budget = self.policy.budget(remaining, others_left=len(fresh) > 1, recent_s=recent)
            gone = self.replicas.watch(camera, instance)
            with self._lock:
                self._in_flight[instance] += 1
                self.counts[instance]["sent"] += 1
            started = self._clock()
            try:
                answer = attempt(instance, started + budget, gone)
            except ReplicaUnavailable as exc:
                attempts.append((instance, exc.reason))
                tried.add(instance)
                with self._lock:
                    self.counts[instance][exc.reason] += 1
                    if exc.reason in ("timeout", "no_reply"):
                        self._suspect[instance] = self._clock() + self.policy.suspect_s
                continue
            finally:
                self.replicas.unwatch(camera, instance, gone)
                with self._lock:
                    self._in_flight[instance] -= 1
            took = self._clock() - started
            with self._lock:
                self.counts[instance]["answered"] += 1
                self._suspect.pop(instance, None)
                last = self._recent.get(camera)
                self._recent[camera] = took if last is None else last + 0.2 * (took - last)
            return answer


def partition_owner(key: int, members: Iterable[str]) -> str:
    """The member that owns frame ``key``: ``sorted(members)[key % n]``.

    Consecutive sequence numbers go round the members in turn, so each of n replicas
    processes every n-th frame.

    Raises:
        ValueError: no members.
    """
    ordered = sorted(set(members))
    if not ordered:
        raise ValueError("a partition needs at least one member")
    return ordered[key % len(ordered)]


def frame_key(sequence: int | None, stamp_ns: int | None = None) -> int:
    """The partition key of a frame: its sequence number when it has one (>= 0), else a
    mix of its timestamp (ROS 2 images carry a stamp, not a counter; stamps are often
    multiples of a period, so they are hashed rather than taken modulo n), else 0."""
    if sequence is not None and sequence >= 0:
        return int(sequence)
    if stamp_ns is None:
        return 0
    z = (int(stamp_ns) + 0x9E3779B97F4A7C15) & 0xFFFFFFFFFFFFFFFF  # splitmix64's finaliser
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & 0xFFFFFFFFFFFFFFFF
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & 0xFFFFFFFFFFFFFFFF
    return z ^ (z >> 31)


class StreamPartition:
    """Which of a camera's stream frames this replica processes.

    The members are the live replicas of the camera plus this instance (it counts itself
    from its start, before its own token comes back to it). See the module docstring for
    what happens while the members change.

    Args:
        replicas: the live replica set (fed from the liveliness tokens).
        camera: the camera id.
        instance: this instance's name.
    """

    def __init__(self, replicas: ReplicaSet, camera: str, instance: str) -> None:
        self.replicas, self.camera, self.instance = replicas, camera, instance
        self.mine = 0
        self.others = 0

    def members(self) -> tuple[str, ...]:
        return tuple(sorted({*self.replicas.live(self.camera), self.instance}))

    def owns(self, key: int) -> bool:
        """Whether this replica processes the frame of partition key ``key``
        (:func:`frame_key`); counted in :attr:`mine` / :attr:`others`."""
        if partition_owner(key, self.members()) == self.instance:
            self.mine += 1
            return True
        self.others += 1
        return False

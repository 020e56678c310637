"""Replica logic without a network: live sets from liveliness events, load sharing,
failover within the caller's timeout, one answer per request, the stream partition.

Fake clocks and fake attempts stand in for Zenoh (``spherefast_service.replicas`` knows
nothing of the wire); the loopback and simulated-network tests run the same logic over
real sessions.
"""

from __future__ import annotations

import collections
import random
import threading

import pytest

from spherefast_service.replicas import (
    AttemptPolicy,
    Dispatcher,
    DispatchTimeout,
    ReplicaSet,
    ReplicaUnavailable,
    StreamPartition,
    frame_key,
    partition_owner,
)


class FakeClock:
    """A monotonic clock that moves only when told (or when the dispatcher sleeps)."""

    def __init__(self) -> None:
        self.now = 100.0
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.now += seconds


def fixed_backoff(step: float = 0.01):
    return lambda: lambda: step


def dispatcher(replicas: ReplicaSet, clock: FakeClock | None = None, **kw) -> Dispatcher:
    if clock is None:
        return Dispatcher(replicas, backoff=fixed_backoff(), rng=random.Random(0), **kw)
    return Dispatcher(
        replicas,
        backoff=fixed_backoff(),
        clock=clock,
        sleep=clock.sleep,
        rng=random.Random(0),
        **kw,
    )


def two_replicas(camera: str = "front") -> ReplicaSet:
    rs = ReplicaSet()
    rs.update(camera, "gpu1", True)
    rs.update(camera, "gpu0", True)
    return rs


# The live set ----------------------------------------------------------------------------


def test_live_set_follows_join_and_leave_events():
    rs = ReplicaSet()
    assert rs.live("front") == ()
    rs.on_liveliness(("front", "gpu1"), True)
    rs.on_liveliness(("front", "gpu0"), True)
    rs.on_liveliness(("rear", "gpu0"), True)
    rs.on_liveliness(None, True)  # a token that is not a camera's: ignored
    assert rs.live("front") == ("gpu0", "gpu1")
    assert rs.cameras() == {"front": ("gpu0", "gpu1"), "rear": ("gpu0",)}
    rs.on_liveliness(("front", "gpu0"), False)
    rs.on_liveliness(("rear", "gpu0"), False)
    assert rs.live("front") == ("gpu1",)
    assert rs.cameras() == {"front": ("gpu1",)}
    rs.update("front", "gpu1", True)  # a repeated join changes nothing
    assert rs.live("front") == ("gpu1",)


def test_watch_is_set_when_the_replica_leaves_and_at_once_when_it_is_not_live():
    rs = two_replicas()
    ev = rs.watch("front", "gpu0")
    other = rs.watch("front", "gpu1")
    assert not ev.is_set()
    rs.update("front", "gpu0", False)
    assert ev.is_set() and not other.is_set()
    assert rs.watch("front", "gpu0").is_set()  # not live: nothing to wait for
    rs.unwatch("front", "gpu1", other)
    rs.update("front", "gpu1", False)
    assert not other.is_set()  # released: no longer told


def test_wait_live_returns_when_a_replica_joins():
    rs = ReplicaSet()
    assert rs.wait_live("front", 0.01) is False
    threading.Timer(0.05, rs.update, ("front", "gpu0", True)).start()
    assert rs.wait_live("front", 10.0) is True


# Load sharing ----------------------------------------------------------------------------


def test_one_client_alternates_between_two_replicas():
    rs = two_replicas()
    d = dispatcher(rs)
    served = collections.Counter(
        d.call("front", lambda i, dl, gone: i, timeout=1.0) for _ in range(100)
    )
    assert served == {"gpu0": 50, "gpu1": 50}
    assert {i: c["answered"] for i, c in d.counts.items()} == {"gpu0": 50, "gpu1": 50}


def test_eight_clients_spread_requests_over_two_replicas_40_to_60_percent():
    rs = two_replicas()
    clients = [Dispatcher(rs, backoff=fixed_backoff(), rng=random.Random(s)) for s in range(8)]
    served: collections.Counter[str] = collections.Counter()
    rng = random.Random(1)
    for _ in range(801):  # the clients' requests interleaved at random
        served[rng.choice(clients).call("front", lambda i, dl, g: i, timeout=1.0)] += 1
    share = served["gpu0"] / sum(served.values())
    assert 0.4 <= share <= 0.6, served


def test_concurrent_requests_go_to_the_replica_with_fewer_in_flight():
    rs = two_replicas()
    d = dispatcher(rs)
    entered: list[str] = []
    release = threading.Event()
    both_in = threading.Barrier(3)

    def slow(instance, deadline, gone):
        entered.append(instance)
        both_in.wait(5)
        release.wait(5)
        return instance

    threads = [
        threading.Thread(target=d.call, args=("front", slow), kwargs={"timeout": 5})
        for _ in range(2)
    ]
    for t in threads:
        t.start()
    both_in.wait(5)
    assert sorted(entered) == ["gpu0", "gpu1"]  # never both on one replica
    assert d.in_flight() == {"gpu0": 1, "gpu1": 1}
    release.set()
    for t in threads:
        t.join(5)
    assert d.in_flight() == {}


# Failover --------------------------------------------------------------------------------


def test_a_replica_that_does_not_reply_is_retried_on_the_other_then_avoided():
    clock = FakeClock()
    rs = two_replicas()
    d = dispatcher(rs, clock, policy=AttemptPolicy(suspect_s=2.0))
    asked: list[str] = []

    def attempt(instance, deadline, gone):
        asked.append(instance)
        if instance == "gpu0":
            raise ReplicaUnavailable(instance, "no_reply")
        return f"answer from {instance}"

    answers = [d.call("front", attempt, timeout=2.0) for _ in range(4)]
    assert answers == ["answer from gpu1"] * 4
    # gpu0 is asked once, then suspect: the next requests go straight to gpu1
    assert asked.count("gpu0") == 1 and asked.count("gpu1") == 4
    assert d.counts["gpu0"]["no_reply"] == 1 and d.counts["gpu1"]["answered"] == 4
    clock.now += 2.5  # suspicion over: gpu0 gets its turn again
    asked.clear()
    for _ in range(2):
        d.call("front", attempt, timeout=2.0)
    assert "gpu0" in asked


def test_a_replica_dying_mid_request_hands_it_to_the_survivor():
    rs = two_replicas()
    d = dispatcher(rs)
    waiting = threading.Event()

    def attempt(instance, deadline, gone):
        if instance == "gpu0":  # waits for its answer until its token goes
            waiting.set()
            if gone.wait(10):
                raise ReplicaUnavailable(instance, "gone")
            raise AssertionError("gpu0's departure was not signalled")
        return instance

    d.pick = lambda candidates: sorted(candidates)[0]  # gpu0 first, for the test
    threading.Thread(target=lambda: (waiting.wait(5), rs.update("front", "gpu0", False))).start()
    assert d.call("front", attempt, timeout=20.0) == "gpu1"
    assert d.counts["gpu0"]["gone"] == 1
    assert rs.live("front") == ("gpu1",)
    # New requests go to the survivor at once.
    assert d.call("front", attempt, timeout=1.0) == "gpu1"


def test_a_hung_replica_gets_its_share_of_the_timeout_then_the_other_answers():
    clock = FakeClock()
    rs = two_replicas()
    d = dispatcher(rs, clock, policy=AttemptPolicy(share=0.5, min_attempt_s=0.5))
    d.pick = lambda candidates: sorted(candidates)[0]
    budgets: dict[str, float] = {}

    def attempt(instance, deadline, gone):
        budgets[instance] = deadline - clock.now
        if instance == "gpu0":
            clock.now = deadline  # waited its whole share
            raise ReplicaUnavailable(instance, "timeout")
        return instance

    assert d.call("front", attempt, timeout=4.0) == "gpu1"
    assert budgets == {"gpu0": 2.0, "gpu1": 2.0}  # half of 4 s, then all that is left


def test_an_attempt_waits_a_few_recent_answer_times_while_another_replica_could_answer():
    clock = FakeClock()
    rs = two_replicas()
    d = dispatcher(rs, clock, policy=AttemptPolicy(share=0.5, min_attempt_s=0.5, latency_factor=4))
    d.pick = lambda candidates: sorted(candidates)[-1]  # gpu1 while it answers
    budgets: list[float] = []

    def attempt(instance, deadline, gone):
        budgets.append(round(deadline - clock.now, 6))
        if instance == "gpu1" and len(budgets) > 3:
            clock.now = deadline  # gpu1's host cut off: no answer, no word
            raise ReplicaUnavailable(instance, "timeout")
        clock.now += 0.25  # answered in 0.25 s
        return instance

    answers = [d.call("front", attempt, timeout=10.0) for _ in range(4)]
    assert answers == ["gpu1", "gpu1", "gpu1", "gpu0"]
    # first 5 s (half of 10: no answer time known yet), then 4 x 0.25 s; the last
    # candidate (gpu0, after gpu1's timeout) gets all that is left
    assert budgets == [5.0, 1.0, 1.0, 1.0, 9.0]


def test_all_replicas_busy_pauses_then_retries_within_the_timeout():
    clock = FakeClock()
    rs = two_replicas()
    d = dispatcher(rs, clock)
    refusals = iter(range(3))

    def attempt(instance, deadline, gone):
        if next(refusals, None) is not None:
            raise ReplicaUnavailable(instance, "busy", "16 requests in flight")
        return instance

    assert d.call("front", attempt, timeout=1.0) in ("gpu0", "gpu1")
    assert clock.sleeps == [0.01]  # both refused once: one pause, then a third try answers


def test_timeout_says_what_each_attempt_got():
    clock = FakeClock()
    rs = two_replicas()
    d = dispatcher(rs, clock)

    def attempt(instance, deadline, gone):
        clock.now += 0.3
        raise ReplicaUnavailable(instance, "busy")

    with pytest.raises(
        DispatchTimeout, match=r"camera 'front': no replica answered within 1 s; gpu\d \(busy\)"
    ) as err:
        d.call("front", attempt, timeout=1.0)
    assert err.value.last_reason == "busy"
    # 0.3 s each: both, a 0.01 s pause, both again (started at 0.61 and 0.91 s)
    assert [i for i, _ in err.value.attempts] == ["gpu1", "gpu0", "gpu0", "gpu1"]


def test_no_live_replica_waits_for_one_to_join():
    rs = ReplicaSet()
    d = dispatcher(rs)
    threading.Timer(0.05, rs.update, ("front", "gpu0", True)).start()
    assert d.call("front", lambda i, dl, g: i, timeout=10.0) == "gpu0"
    with pytest.raises(DispatchTimeout, match="no live replica to ask") as err:
        d.call("rear", lambda i, dl, g: i, timeout=0.05)
    assert err.value.attempts == []


def test_an_error_that_retrying_cannot_cure_is_raised_at_once():
    rs = two_replicas()
    d = dispatcher(rs)
    asked = []

    def attempt(instance, deadline, gone):
        asked.append(instance)
        raise ValueError("bad_frame: truncated")

    with pytest.raises(ValueError, match="bad_frame: truncated"):
        d.call("front", attempt, timeout=5.0)
    assert len(asked) == 1 and d.in_flight() == {}


def test_under_random_faults_every_request_ends_in_exactly_one_outcome():
    """8 client threads, replicas joining and leaving, attempts failing at random: each
    call returns one answer (or one timeout), every answer is its own request's."""
    rs = ReplicaSet()
    for name in ("a", "b", "c"):
        rs.update("front", name, True)
    outcomes: collections.Counter[str] = collections.Counter()
    lock = threading.Lock()
    stop = threading.Event()

    def churn() -> None:
        rng = random.Random(7)
        while not stop.is_set():
            name = rng.choice("abc")
            rs.update("front", name, rng.random() < 0.6)
            stop.wait(0.001)

    def client(seed: int) -> None:
        rng = random.Random(seed)
        d = Dispatcher(rs, backoff=fixed_backoff(0.001), rng=random.Random(seed))
        for n in range(60):
            request = (seed, n)

            def attempt(instance, deadline, gone, request=request):
                r = rng.random()
                if r < 0.2:
                    raise ReplicaUnavailable(
                        instance, rng.choice(["gone", "no_reply", "busy", "timeout"])
                    )
                return request

            try:
                got = d.call("front", attempt, timeout=2.0)
                key = "answered" if got == request else "wrong answer"
            except DispatchTimeout:
                key = "timeout"
            with lock:
                outcomes[key] += 1

    churner = threading.Thread(target=churn)
    churner.start()
    clients = [threading.Thread(target=client, args=(s,)) for s in range(8)]
    for t in clients:
        t.start()
    for t in clients:
        t.join(60)
    stop.set()
    churner.join(5)
    assert sum(outcomes.values()) == 8 * 60
    assert outcomes["wrong answer"] == 0
    assert outcomes["answered"] >= 8 * 60 * 0.9, outcomes


def test_attempt_policy_and_reasons_are_validated():
    with pytest.raises(ValueError, match=r"share must be in \(0, 1\], got 0"):
        AttemptPolicy(share=0)
    with pytest.raises(ValueError, match="min_attempt_s must be > 0"):
        AttemptPolicy(min_attempt_s=0)
    with pytest.raises(ValueError, match="suspect_s must be >= 0"):
        AttemptPolicy(suspect_s=-1)
    with pytest.raises(ValueError, match="latency_factor must be >= 0"):
        AttemptPolicy(latency_factor=-1)
    with pytest.raises(ValueError, match="reason must be one of"):
        ReplicaUnavailable("gpu0", "tired")
    p = AttemptPolicy(share=0.5, min_attempt_s=0.5)
    assert p.budget(10.0, others_left=True) == 5.0
    assert p.budget(0.6, others_left=True) == 0.5  # the floor
    assert p.budget(0.3, others_left=True) == 0.3  # never more than is left
    assert p.budget(10.0, others_left=False) == 10.0  # the last candidate gets it all
    assert p.budget(10.0, others_left=True, recent_s=0.5) == 2.0  # 4 recent answer times
    assert p.budget(10.0, others_left=True, recent_s=0.01) == 0.5  # the floor again
    assert p.budget(10.0, others_left=False, recent_s=0.5) == 10.0


# The stream partition --------------------------------------------------------------------


def test_each_frame_is_owned_by_exactly_one_replica_when_views_agree():
    rs = ReplicaSet()
    for name in ("gpu2", "gpu0", "gpu1"):
        rs.update("front", name, True)
    parts = [StreamPartition(rs, "front", n) for n in ("gpu0", "gpu1", "gpu2")]
    for k in range(300):
        assert sum(p.owns(k) for p in parts) == 1
        assert partition_owner(k, rs.live("front")) == ("gpu0", "gpu1", "gpu2")[k % 3]
    assert [p.mine for p in parts] == [100, 100, 100]
    assert [p.others for p in parts] == [200, 200, 200]


def test_membership_change_windows_are_as_documented():
    # gpu0 and gpu1 see only gpu0 (gpu1 has just started: its token has not reached
    # gpu0, nor come back to itself): gpu1 counts itself, so its frames are processed twice
    view0, view1 = ReplicaSet(), ReplicaSet()
    view0.update("front", "gpu0", True)
    view1.update("front", "gpu0", True)
    p0, p1 = StreamPartition(view0, "front", "gpu0"), StreamPartition(view1, "front", "gpu1")
    counts = collections.Counter(p0.owns(k) + p1.owns(k) for k in range(100))
    assert counts == {1: 50, 2: 50}  # gpu1's half, twice
    view0.update("front", "gpu1", True)  # the token arrives: once each again
    assert all(p0.owns(k) + p1.owns(k) == 1 for k in range(100))
    # gpu1 dies; until gpu0 hears of it, gpu1's half is processed by nobody
    assert sum(p0.owns(k) for k in range(100)) == 50
    view0.update("front", "gpu1", False)
    assert all(p0.owns(k) for k in range(100))


def test_frame_keys_spread_stamps_that_are_multiples_of_a_period():
    assert frame_key(41) == 41
    assert frame_key(None) == 0
    stamps = [1_700_000_000_000_000_000 + i * 33_333_000 for i in range(1000)]
    owners = collections.Counter(partition_owner(frame_key(-1, s), ["a", "b"]) for s in stamps)
    assert 400 <= owners["a"] <= 600, owners
    with pytest.raises(ValueError, match="at least one member"):
        partition_owner(3, [])

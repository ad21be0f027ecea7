"""The runner's ordering invariant (common/runner.py, ``ServiceContext._deliver``) as a property: several
publisher threads hand in samples (and ``call_soon`` work) while handlers of random durations run; every
item is handled exactly once, one handler at a time, and each thread's items in the order it handed them in."""

from __future__ import annotations

import logging
import random
import sys
import threading
import time

from hypothesis import given, settings
from hypothesis import strategies as st

from common import config as cfgmod
from common.clock import WallClock
from common.runner import ServiceContext
from tests.conftest import wait_until

# one item: (handler duration in µs, how it busies itself: sleep (the GIL is let go) or spin, handed in
# by call_soon rather than delivered like a sample)
ITEM = st.tuples(st.integers(0, 300), st.booleans(), st.booleans())
PUBLISHERS = st.lists(st.lists(ITEM, min_size=1, max_size=15), min_size=1, max_size=4)


class JitterLock:
    """A lock that lets other threads run around each acquire and release (a random sleep of 0–50 µs):
    the windows between the runner's steps open wide enough for the races it must be immune to."""

    def __init__(self, rng: random.Random) -> None:
        self._lock = threading.Lock()
        self._rng = rng

    def _jitter(self) -> None:
        if self._rng.random() < 0.5:
            time.sleep(self._rng.random() * 5e-5)

    def acquire(self, blocking: bool = True, timeout: float = -1) -> bool:
        self._jitter()
        return self._lock.acquire(blocking, timeout)

    def release(self) -> None:
        self._lock.release()
        self._jitter()

    def __enter__(self) -> bool:
        return self.acquire()

    def __exit__(self, *_exc: object) -> None:
        self.release()


def busy(us: int, sleep: bool) -> None:
    if sleep:
        time.sleep(us / 1e6)
        return
    end = time.perf_counter() + us / 1e6
    while time.perf_counter() < end:
        pass


@settings(max_examples=100, deadline=None)
@given(PUBLISHERS, st.booleans(), st.integers(0, 2**32 - 1))
def test_items_are_handled_once_one_at_a_time_in_each_publishers_order(publishers, idle_loop_first, seed):
    ctx = ServiceContext(name="order", robot_config=cfgmod.RobotConfig(), config=None, bus=None,  # type: ignore[arg-type]
                         clock=WallClock(), log=logging.getLogger("test"))
    rng = random.Random(seed)  # a plain one: hypothesis's own random may not be drawn from other threads
    ctx._lock, ctx._qlock = JitterLock(rng), JitterLock(rng)  # type: ignore[assignment]
    handled: list[tuple[int, int]] = []
    active = [0]
    overlaps = [0]
    threads_seen: set[int] = set()

    def handler(item: tuple[int, int, int, bool], _key: str) -> None:
        if active[0]:
            overlaps[0] += 1
        active[0] += 1
        pid, i, us, sleep = item
        threads_seen.add(threading.get_ident())
        handled.append((pid, i))
        busy(us, sleep)
        active[0] -= 1

    loop = threading.Thread(target=ctx.spin, name="loop", daemon=True)
    loop.start()
    if idle_loop_first:  # the loop asleep in its queue wait, or still starting: both are allowed
        assert wait_until(lambda: ctx._loop_ident != 0, 10)
    go = threading.Event()

    def publish(pid: int, items: list[tuple[int, bool, bool]]) -> None:
        go.wait()
        for i, (us, sleep, soon) in enumerate(items):
            if soon:
                ctx.call_soon(lambda it=(pid, i, us, sleep): handler(it, "soon"))
            else:
                ctx._deliver(handler, (pid, i, us, sleep), f"pub{pid}")

    pubs = [threading.Thread(target=publish, args=(pid, items)) for pid, items in enumerate(publishers)]
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-5)  # threads switch often: the races the locks guard against come up
    try:
        for t in pubs:
            t.start()
        go.set()
        for t in pubs:
            t.join(30)
        total = sum(len(items) for items in publishers)
        assert wait_until(lambda: len(handled) == total, 10), (len(handled), total)
    finally:
        sys.setswitchinterval(interval)
        ctx.stop()
        loop.join(10)
    assert not loop.is_alive()
    assert overlaps[0] == 0
    assert sorted(handled) == sorted((pid, i) for pid, items in enumerate(publishers) for i in range(len(items)))
    for pid, items in enumerate(publishers):
        assert [i for p, i in handled if p == pid] == list(range(len(items)))
    assert ctx._pending == 0

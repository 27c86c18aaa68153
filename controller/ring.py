"""Thread-safe history of recent samples and latest-only subscriptions for the control loop.

The 25 Hz loop publishes every step; consumers (browser telemetry, recorder, UI) run at their own pace.
Neither structure may ever make the producer wait on a consumer: ``RingBuffer.append`` and
``SampleHub.publish`` only take short, uncontended locks and never block on I/O or on a reader.
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Generic, TypeVar

T = TypeVar("T")


class RingBuffer(Generic[T]):
    """The last ``capacity`` items appended, oldest first."""

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self._items: deque[T] = deque(maxlen=capacity)
        self._lock = threading.Lock()
        self._total = 0

    @property
    def capacity(self) -> int:
        return self._items.maxlen or 0

    @property
    def total(self) -> int:
        """Items appended since creation (including those already evicted)."""
        return self._total

    def append(self, item: T) -> None:
        with self._lock:
            self._items.append(item)
            self._total += 1

    def snapshot(self, last: int | None = None) -> list[T]:
        """Copy of the buffered items (only the newest ``last`` when given), oldest first."""
        with self._lock:
            items = list(self._items)
        if last is not None:
            items = items[-last:] if last > 0 else []
        return items

    def latest(self) -> T | None:
        with self._lock:
            return self._items[-1] if self._items else None

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)


class Subscription(Generic[T]):
    """Single-slot mailbox holding only the newest published sample.

    A slow reader skips samples (counted in ``dropped``) instead of queueing them, so it always sees
    fresh data and can never build a backlog that slows the producer or grows memory.
    """

    def __init__(self, hub: SampleHub[T] | None = None) -> None:
        self._cond = threading.Condition(threading.Lock())
        self._slot: T | None = None
        self._has_sample = False
        self._closed = False
        self._dropped = 0
        self._delivered = 0
        self._hub = hub

    @property
    def dropped(self) -> int:
        """Samples overwritten before this subscriber read them."""
        return self._dropped

    @property
    def delivered(self) -> int:
        return self._delivered

    @property
    def closed(self) -> bool:
        return self._closed

    def offer(self, sample: T) -> None:
        """Replace the slot with ``sample`` (producer side; never blocks on the reader)."""
        with self._cond:
            if self._closed:
                return
            if self._has_sample:
                self._dropped += 1
            self._slot = sample
            self._has_sample = True
            self._cond.notify_all()

    def get(self, timeout_s: float | None = None) -> T | None:
        """The newest sample not yet read, waiting up to ``timeout_s`` (None: forever, 0: poll).

        Returns None on timeout or once the subscription is closed.
        """
        with self._cond:
            if not self._has_sample and not self._closed:
                if timeout_s is None:
                    while not self._has_sample and not self._closed:
                        self._cond.wait()
                elif timeout_s > 0:
                    self._cond.wait_for(lambda: self._has_sample or self._closed, timeout_s)
            if self._closed or not self._has_sample:
                return None
            sample = self._slot
            self._slot = None
            self._has_sample = False
            self._delivered += 1
            return sample

    def close(self) -> None:
        """Stop receiving; wakes a reader blocked in ``get``. Idempotent."""
        with self._cond:
            self._closed = True
            self._slot = None
            self._has_sample = False
            self._cond.notify_all()
        hub, self._hub = self._hub, None
        if hub is not None:
            hub.unsubscribe(self)

    def __enter__(self) -> Subscription[T]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class SampleHub(Generic[T]):
    """Fan-out of published samples to any number of latest-only subscriptions."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subs: tuple[Subscription[T], ...] = ()

    def subscribe(self) -> Subscription[T]:
        sub: Subscription[T] = Subscription(self)
        with self._lock:
            self._subs = (*self._subs, sub)
        return sub

    def unsubscribe(self, sub: Subscription[T]) -> None:
        with self._lock:
            self._subs = tuple(s for s in self._subs if s is not sub)

    @property
    def subscriber_count(self) -> int:
        return len(self._subs)

    def publish(self, sample: T) -> None:
        # The tuple is replaced, never mutated, so iterating the snapshot needs no lock.
        for sub in self._subs:
            sub.offer(sample)

    def close_all(self) -> None:
        with self._lock:
            subs, self._subs = self._subs, ()
        for sub in subs:
            sub.close()

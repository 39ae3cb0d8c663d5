"""Admission control (``docs/conventions.md``, Overload), shared by both transports.

At most ``max_concurrency`` frames are computed at once and ``max_queue`` more may wait for
a slot; a frame beyond them is refused at once — 503 ``overloaded`` with ``Retry-After``
(gRPC UNAVAILABLE, ``problem-code: overloaded``) — instead of queueing without bound. A frame
whose deadline passes while it waits is dropped without being computed. The admission
decision is taken on the event loop, before the body is parsed (a refused frame costs almost
nothing); the wait for a slot happens on the worker thread that will compute the frame.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

from service.api.errors import ApiError
from service.api.metrics import Metrics


class Admission:
    """Counts of the frames computing and waiting, and the slots they wait for.

    Args:
        concurrency: frames computed at once.
        queue: frames that may wait for a slot.
        metrics: where in-flight, queued and shed frames are shown.
    """

    def __init__(self, concurrency: int, queue: int, metrics: Metrics | None = None) -> None:
        self.concurrency, self.queue = concurrency, queue
        self._lock = threading.Lock()
        self._slots = threading.Semaphore(concurrency)
        self.admitted = 0  # computing + waiting
        self.metrics = metrics

    def admit(self, transport: str) -> Ticket:
        """A ticket for one frame, or 503 ``overloaded`` when computing and waiting are full.

        Raises:
            ApiError: 503 ``overloaded`` (``retry_after_s`` set).
        """
        with self._lock:
            if self.admitted >= self.concurrency + self.queue:
                if self.metrics is not None:
                    self.metrics.shed.labels(transport).inc()
                raise OverloadedError(self.concurrency, self.queue)
            self.admitted += 1
            self._show()
        return Ticket(self)

    def _show(self) -> None:
        if self.metrics is not None:
            self.metrics.queued.set(max(self.admitted - self.concurrency, 0))

    def _leave(self) -> None:
        with self._lock:
            self.admitted -= 1
            self._show()


class OverloadedError(ApiError):
    """503 ``overloaded``: come back after ``retry_after_s`` seconds."""

    def __init__(self, concurrency: int, queue: int, detail: str | None = None) -> None:
        super().__init__(503, "overloaded", detail or f"{concurrency} frames are computing "
                         f"and {queue} waiting: try again shortly")
        self.retry_after_s = 1

    @classmethod
    def requests(cls, limit: int) -> OverloadedError:
        """Too many requests in flight on the transport."""
        return cls(0, 0, f"{limit} requests are in flight: try again shortly")

    @classmethod
    def memory(cls, limit: int) -> OverloadedError:
        """Large bodies already hold the memory budget."""
        return cls(0, 0, f"large request bodies already hold {limit} bytes: try again "
                   "shortly, or send a smaller image")


class Cancelled(Exception):
    """The caller went away before its frame was computed (nothing is answered)."""


class Ticket:
    """One admitted frame: wait for a slot (on the worker thread), compute, leave.

    The transport that admitted the frame calls :meth:`abandon` when it stops waiting for
    the answer (done, or its caller went away): a frame still computing keeps its slot and
    its admission until it ends, so cancelled calls never compute outside admission control;
    a frame abandoned before its slot is never computed.
    """

    def __init__(self, admission: Admission) -> None:
        self.admission = admission
        self._done = False
        self._lock = threading.Lock()
        self._working = self._abandoned = False

    @contextmanager
    def slot(self, deadline: float | None = None) -> Iterator[None]:
        """Hold a computing slot; ``deadline`` (``time.monotonic()``) bounds the wait.

        Raises:
            ApiError: 504 ``deadline_exceeded`` when the deadline passes while waiting (the
            frame is dropped without being computed).
        """
        admission = self.admission
        with self._lock:
            if self._abandoned:
                raise Cancelled
            self._working = True
        timeout = None if deadline is None else max(deadline - time.monotonic(), 0.0)
        waited = time.perf_counter()
        acquired = admission._slots.acquire(timeout=timeout)
        if admission.metrics is not None:
            admission.metrics.phases.labels("queue").observe(time.perf_counter() - waited)
        if not acquired:
            self.leave()
            raise ApiError(504, "deadline_exceeded", "the deadline passed while the frame "
                           "waited for a slot; it was not computed")
        metrics = admission.metrics
        if metrics is not None:
            metrics.in_flight.inc()
        started = time.perf_counter()
        try:
            yield
        finally:
            admission._slots.release()
            if metrics is not None:
                metrics.in_flight.dec()
                metrics.phases.labels("compute").observe(time.perf_counter() - started)
            self.leave()

    def leave(self) -> None:
        """Give the admission back (idempotent)."""
        with self._lock:
            if self._done:
                return
            self._done = True
        self.admission._leave()

    def abandon(self) -> None:
        """The transport stops waiting: leave now unless the frame is computing."""
        with self._lock:
            self._abandoned = True
            working = self._working
        if not working:
            self.leave()

"""The node's one inference thread (:class:`Worker`): every torch call of the node runs on it."""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from typing import Generic, TypeVar

T = TypeVar("T")
Pending = TypeVar("Pending")
Task = Callable[[], None]


class WorkerStopped(RuntimeError):
    """The worker has stopped: a job handed to it is not run."""

    def __init__(self) -> None:
        super().__init__("the node's worker has stopped")


class Worker(Generic[Pending]):
    """One thread that runs, in this order of priority: jobs (:meth:`call`), the newest pending
    item (:meth:`offer`; a newer one replaces it unprocessed), and while neither waits, the idle
    task ``idle()`` names (None: wait). ``take(item)`` turns a pending item into its task. Both
    are called with ``lock`` held; the tasks run without it and report their own errors.

    A second thread that ran torch (loading weights, say) would keep a second OpenMP thread team,
    and with more OpenMP threads than cores libgomp stops spinning between parallel regions
    (docs/performance.md, "The node's overhead"): hence one thread for all of it."""

    def __init__(self, lock: threading.Condition, *, take: Callable[[Pending], Task],
                 idle: Callable[[], Task | None], name: str = "hsm_inference") -> None:
        self._lock = lock
        self._take = take
        self._idle = idle
        self._name = name
        self._thread: threading.Thread | None = None
        self._jobs: deque[tuple[Callable[[], object], Future[object]]] = deque()
        #: The item waiting for the thread (under the lock).
        self.pending: Pending | None = None
        #: Whether a pending item or an idle task is being worked on (under the lock).
        self.busy = False
        #: Whether the thread has been told to stop (under the lock).
        self.stopping = False

    @property
    def thread(self) -> threading.Thread | None:
        return self._thread

    def start(self) -> None:
        with self._lock:
            self.stopping = False
        self._thread = threading.Thread(target=self._loop, name=self._name, daemon=True)
        self._thread.start()

    def stop(self, *, timeout_s: float = 30.0) -> None:
        """Stop the thread after the task in flight; jobs still queued fail with WorkerStopped."""
        with self._lock:
            self.stopping = True
            self._lock.notify_all()
        thread = self._thread
        if thread is not None and thread.is_alive() and threading.current_thread() is not thread:
            thread.join(timeout=timeout_s)
        self._thread = None
        with self._lock:
            jobs, self._jobs = self._jobs, deque()
        for _, done in jobs:
            done.set_exception(WorkerStopped())

    def call(self, job: Callable[[], T]) -> T:
        """``job()`` run on the thread, after the task in flight: its result, or its exception
        raised here. Run at once when called on the thread itself."""
        if threading.current_thread() is self._thread:
            return job()
        done: Future[object] = Future()
        with self._lock:
            if self.stopping or self._thread is None:
                raise WorkerStopped()
            self._jobs.append((job, done))
            self._lock.notify_all()
        return done.result()  # type: ignore[return-value]  # the job's own result

    def offer(self, item: Pending) -> bool:
        """Make ``item`` the pending one (called with the lock held); True if it replaced one."""
        replaced = self.pending is not None
        self.pending = item
        self._lock.notify_all()
        return replaced

    def has_work(self) -> bool:
        """Whether a job or a pending item waits (called with the lock held): an idle task ends for it."""
        return self.pending is not None or bool(self._jobs)

    def wait_until_idle(self, *, timeout_s: float) -> None:
        """Wait (with the lock held) until no pending item or idle task is being worked on."""
        self._lock.wait_for(lambda: not self.busy, timeout=timeout_s)

    def _next(self) -> tuple[Callable[[], object], Future[object]] | Task | None:
        """The next job or task, waiting for one (called with the lock held); None to stop."""
        task = None
        while self.pending is None and not self._jobs and not self.stopping:
            task = self._idle()
            if task is not None:
                break
            self._lock.wait()
        if self.stopping:
            return None
        if self._jobs:
            return self._jobs.popleft()
        if task is None:
            item, self.pending = self.pending, None
            assert item is not None  # the wait ended on it
            task = self._take(item)
        self.busy = True
        return task

    def _loop(self) -> None:
        while True:
            with self._lock:
                work = self._next()
            if work is None:
                return
            if isinstance(work, tuple):
                job, done = work
                try:
                    done.set_result(job())
                except BaseException as error:  # the caller re-raises it
                    done.set_exception(error)
                continue
            try:
                work()
            finally:
                with self._lock:
                    self.busy = False
                    self._lock.notify_all()

"""The thread-safe hand-off of supervisor commands: a :class:`Request` is put on the
:class:`CommandQueue` by ``Supervisor.submit`` in any thread and applied at the start of a tick in
the loop's thread; ``wait(timeout_s)`` gives its result or raises its error.
docs/ARCHITECTURE.md, "The supervisor".
"""

from __future__ import annotations

import collections
import threading
from typing import Any, Callable

from ssgmt_rt.runtime.plans import SupervisorError


class Request:
    """A queued command: ``wait(timeout_s)`` returns its result or raises its error."""

    __slots__ = ("name", "kwargs", "result", "error", "_done", "_lock", "_state")

    def __init__(self, name: str, kwargs: dict):
        self.name = name
        self.kwargs = kwargs
        self.result: Any = None
        self.error: BaseException | None = None
        self._done = threading.Event()
        self._lock = threading.Lock()
        self._state = "queued"  # queued → started | cancelled

    def take(self) -> bool:
        """The loop's thread: claim the request for applying (False if it was cancelled)."""
        with self._lock:
            if self._state == "cancelled":
                return False
            self._state = "started"
            return True

    def cancel(self) -> bool:
        """Withdraw a request that has not been applied (True); False if it is already applied."""
        with self._lock:
            if self._state == "queued":
                self._state = "cancelled"
                return True
            return False

    def finish(self, result: Any = None, error: BaseException | None = None) -> None:
        self.result, self.error = result, error
        self._done.set()

    @property
    def done(self) -> bool:
        return self._done.is_set()

    def wait(self, timeout_s: float | None = None) -> Any:
        if not self._done.wait(timeout_s):
            raise TimeoutError(
                f"command {self.name!r} not applied within {timeout_s} s (is the loop running?)"
            )
        if self.error is not None:
            raise self.error
        return self.result


class CommandQueue(collections.deque[Request]):
    """The requests not yet applied: ``put`` from any thread, ``drain`` in the loop's. A deque
    (atomic append/popleft): the loop never waits on a lock held by another thread."""

    def __init__(self) -> None:
        super().__init__()
        self.applied = 0  # requests applied (or refused by their command) so far

    def put(self, name: str, kwargs: dict) -> Request:
        req = Request(name, kwargs)
        self.append(req)
        return req

    def drain(self, apply: Callable[[str, dict], Any]) -> None:
        """Apply each queued request not cancelled, by ``apply(name, kwargs)``; its error (a bug
        in a command as a SupervisorError naming it: it must not kill the loop) goes to its waiter."""
        while self:
            req = self.popleft()
            if not req.take():
                continue
            try:
                result = apply(req.name, req.kwargs)
            except SupervisorError as exc:
                req.finish(error=exc)
            except Exception as exc:
                req.finish(error=SupervisorError(f"{req.name}: {type(exc).__name__}: {exc}"))
            else:
                req.finish(result)
            self.applied += 1

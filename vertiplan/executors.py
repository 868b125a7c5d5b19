"""Where independent jobs run: in this process, on a local process pool, or as Ray tasks.

One small interface serves every scaled-out job of the library (the closed-loop suite's episodes,
`vertiplan collect`'s episodes), so `--executor ray --ray-address ...` means the same everywhere::

    with make_executor("ray", workers=4, ray_address=None) as ex:    # or "process"
        handles = [ex.submit(fn, *args) for args in jobs]
        while handles:
            done, handles = ex.wait(handles)                        # at least one finished
            for h in done:
                use(ex.result(h))

``fn`` must be a module-level function (pickled by reference for the pool and for Ray workers, which
import the installed vertiplan). Results come back to the caller, which alone writes the outputs:
a Ray worker on another machine never needs the caller's file system.

- ``"process"``: ``concurrent.futures.ProcessPoolExecutor`` of ``workers`` processes
  (``start_method`` "fork" / "spawn" / ..., default "spawn"; ``initializer`` run in each worker);
  with ``workers=1`` jobs run in this process, one by one, as they are waited for.
- ``"ray"``: ``ray.init(address=ray_address)`` unless Ray is already initialised (``None`` starts a
  local instance with ``workers`` CPUs; an address joins an existing cluster); each job is a task
  with ``num_cpus=1``. A Ray instance started here is shut down on exit.
"""

from __future__ import annotations

import multiprocessing
import signal
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any

__all__ = ["EXECUTORS", "Executor", "make_executor"]

EXECUTORS = ("process", "ray")


class Executor:
    """Submit / wait / result over one backend (module docstring). A context manager."""

    def __init__(self, kind: str, workers: int) -> None:
        self.kind = kind
        self.workers = workers

    def submit(self, fn: Callable[..., Any], *args: Any) -> Any:
        """Start ``fn(*args)``; returns a handle."""
        raise NotImplementedError

    def wait(self, handles: Sequence[Any]) -> tuple[list[Any], list[Any]]:
        """Block until at least one of ``handles`` is finished -> (finished, still pending)."""
        raise NotImplementedError

    def result(self, handle: Any) -> Any:
        """The finished job's return value (its exception re-raised here)."""
        raise NotImplementedError

    def cancel(self, handles: Sequence[Any]) -> None:
        """Best effort: drop jobs not started yet."""

    def close(self, abort: bool = False) -> None:
        """Release the workers; ``abort``: stop the running jobs too instead of waiting for them."""

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, exc_type: Any, *exc: Any) -> None:
        # an exception (Ctrl-C included) leaves the block: stop the workers, do not wait for their jobs
        self.close(abort=exc_type is not None)


class _Inline(Executor):
    """workers=1: jobs run in this process, one at a time, when waited for (so a caller that submits
    everything and then waits still gets -- and can save -- each result as soon as it exists)."""

    def submit(self, fn: Callable[..., Any], *args: Any) -> Any:
        return [fn, args, None]  # [fn, args, (ok, value) once run]

    def wait(self, handles: Sequence[Any]) -> tuple[list[Any], list[Any]]:
        h = handles[0]
        if h[2] is None:
            try:
                h[2] = (True, h[0](*h[1]))
            except Exception as e:  # noqa: BLE001 - re-raised by result(), like a future's
                h[2] = (False, e)
        return [h], list(handles[1:])

    def result(self, handle: Any) -> Any:
        if handle[2] is None:
            self.wait([handle])
        ok, value = handle[2]
        if not ok:
            raise value
        return value


class _Pool(Executor):
    def __init__(
        self, workers: int, start_method: str | None, initializer: Callable[[], None] | None
    ) -> None:
        super().__init__("process", workers)
        method = start_method or "spawn"
        self._pool = ProcessPoolExecutor(
            max_workers=workers, mp_context=multiprocessing.get_context(method), initializer=initializer
        )
        self._started = False

    def submit(self, fn: Callable[..., Any], *args: Any) -> Any:
        # The pool starts its workers in the first submit. They start with SIGINT ignored (an ignored
        # signal stays ignored across exec, and Python then installs no KeyboardInterrupt handler), so
        # a terminal's Ctrl-C, sent to the whole process group, reaches only this process, which then
        # shuts the workers down (close(abort=True)) instead of each worker dying with a traceback.
        if self._started or threading.current_thread() is not threading.main_thread():
            return self._pool.submit(fn, *args)
        old = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            return self._pool.submit(fn, *args)
        finally:
            signal.signal(signal.SIGINT, old)
            self._started = True

    def wait(self, handles: Sequence[Any]) -> tuple[list[Any], list[Any]]:
        done, _ = wait(handles, return_when=FIRST_COMPLETED)
        return [h for h in handles if h in done], [h for h in handles if h not in done]

    def result(self, handle: Any) -> Any:
        return handle.result()

    def cancel(self, handles: Sequence[Any]) -> None:
        for h in handles:
            h.cancel()

    def close(self, abort: bool = False) -> None:
        if abort:
            # the running jobs are dropped (their results would be lost anyway): terminate the workers
            # so shutdown() does not wait for them (ProcessPoolExecutor has no public API for this)
            procs = getattr(self._pool, "_processes", None) or {}
            for proc in list(procs.values()):
                proc.terminate()
        self._pool.shutdown(wait=True, cancel_futures=True)


class _Ray(Executor):
    def __init__(self, workers: int, ray_address: str | None) -> None:
        try:
            import ray  # optional dependency (the ray extra), heavy: only for --executor ray
        except ImportError as e:  # the optional extra
            raise ValueError("--executor ray needs Ray: pip install 'vertiplan[ray]'") from e
        super().__init__("ray", workers)
        self._ray = ray
        self._started = False
        if not ray.is_initialized():
            ray.init(address=ray_address, num_cpus=None if ray_address else workers, include_dashboard=False)
            self._started = True
        self._remote: dict[Callable[..., Any], Any] = {}

    def submit(self, fn: Callable[..., Any], *args: Any) -> Any:
        task = self._remote.get(fn)
        if task is None:
            task = self._remote[fn] = self._ray.remote(num_cpus=1)(fn)
        return task.remote(*args)

    def wait(self, handles: Sequence[Any]) -> tuple[list[Any], list[Any]]:
        done, pending = self._ray.wait(list(handles), num_returns=1)
        return list(done), list(pending)

    def result(self, handle: Any) -> Any:
        return self._ray.get(handle)

    def cancel(self, handles: Sequence[Any]) -> None:
        for h in handles:
            self._ray.cancel(h)

    def close(self, abort: bool = False) -> None:
        if self._started:
            self._ray.shutdown()
            self._started = False


def make_executor(
    kind: str = "process",
    workers: int = 1,
    *,
    ray_address: str | None = None,
    start_method: str | None = None,
    initializer: Callable[[], None] | None = None,
) -> Executor:
    """An :class:`Executor` of ``kind`` ("process" or "ray") with ``workers`` (module docstring).
    Bad input (an unknown kind, workers < 1, a Ray address with the process executor, Ray missing)
    is a ValueError naming it."""
    if kind not in EXECUTORS:
        raise ValueError(f"executor must be one of {', '.join(EXECUTORS)}, got {kind!r}")
    if int(workers) != workers or int(workers) < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    if kind == "process" and ray_address:
        raise ValueError("--ray-address needs --executor ray")
    if kind == "ray":
        return _Ray(int(workers), ray_address)
    if int(workers) == 1:  # (``initializer`` is for pool workers, never run on the caller)
        return _Inline("process", 1)
    return _Pool(int(workers), start_method, initializer)

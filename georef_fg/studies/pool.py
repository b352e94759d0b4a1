"""A local process pool that survives a worker's death (the default executor of a study).

`concurrent.futures.ProcessPoolExecutor` marks the whole pool broken when one worker process dies (e.g. a
segmentation fault inside a compiled library): every running and pending future fails and no further task can
be submitted, so one crashing estimator would lose a whole study. `CrashSafePool` keeps one pipe per worker
process, knows which task each worker runs, and when a worker dies fails only that task's future (with
`WorkerCrashed`, naming the exit code) and starts a new worker; the other workers go on. Results and
exceptions travel pickled, as with ProcessPoolExecutor; workers are started with the "spawn" method.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import queue
import signal
import threading
import traceback
from concurrent.futures import Executor, Future
from multiprocessing.connection import Connection, wait
from typing import Any, Callable


class WorkerCrashed(RuntimeError):
    """The worker process running a task died before it returned (exitcode: negative = killed by signal)."""

    def __init__(self, exitcode: int | None):
        self.exitcode = exitcode
        sig = ""
        if exitcode is not None and exitcode < 0:
            try:
                sig = f" ({signal.Signals(-exitcode).name})"
            except ValueError:
                pass
        super().__init__(f"the worker process died while running the task (exit code {exitcode}{sig})")

    def __reduce__(self):
        return (WorkerCrashed, (self.exitcode,))


def _worker_main(conn: Connection) -> None:
    """Worker loop: receive (fn, args, kwargs), send ("ok", result) or ("err", exception); None ends it."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C is the parent's to handle
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        if job is None:
            return
        fn, args, kwargs = job
        try:
            out: tuple[str, Any] = ("ok", fn(*args, **kwargs))
        except BaseException as e:  # noqa: BLE001 - sent to the caller's future
            out = ("err", e)
        try:
            conn.send(out)
        except Exception as e:  # noqa: BLE001 - an unpicklable result or exception: send it as text
            text = "".join(traceback.format_exception(out[1])) if out[0] == "err" else repr(type(out[1]))
            conn.send(("err", RuntimeError(f"could not send the task's result ({type(e).__name__}: {e}): {text}")))


class _Worker:
    def __init__(self, ctx):
        self.conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=_worker_main, args=(child,), daemon=True)
        self.proc.start()
        child.close()
        self.future: Future | None = None


class CrashSafePool(Executor):
    """`max_workers` worker processes; a worker that dies fails only its own task (WorkerCrashed)."""

    def __init__(self, max_workers: int | None = None):
        self._n = max(1, int(max_workers or os.cpu_count() or 1))
        self._ctx = mp.get_context("spawn")
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._wake_r, self._wake_w = self._ctx.Pipe(duplex=False)
        self._lock = threading.Lock()
        self._shutdown = False
        self._workers: list[_Worker] = []
        self.crashes = 0          # worker deaths seen
        self._kill = False        # set on an exceptional exit: terminate the busy workers
        self._thread = threading.Thread(target=self._loop, name="CrashSafePool", daemon=True)
        self._thread.start()

    # -------------------------------------------------------------------------------------- Executor API
    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future:
        with self._lock:
            if self._shutdown:
                raise RuntimeError("cannot submit after shutdown")
            f: Future = Future()
            self._jobs.put((f, (fn, args, kwargs)))
            self._wake_w.send(b"")
            return f

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        with self._lock:
            if self._shutdown:
                return
            self._shutdown = True
            if cancel_futures:
                while True:
                    try:
                        f, _ = self._jobs.get_nowait()
                    except queue.Empty:
                        break
                    f.cancel()
            self._jobs.put(None)
            self._wake_w.send(b"")
        if wait:
            self._thread.join()

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:          # e.g. Ctrl-C in the caller: stop the workers, drop what is queued
            self._kill = True
            self.shutdown(wait=True, cancel_futures=True)
            return False
        return super().__exit__(exc_type, exc, tb)

    # ---------------------------------------------------------------------------------------- dispatcher
    def _loop(self) -> None:
        pending: list[tuple[Future, tuple]] = []
        stopping = False
        try:
            while True:
                while True:                                   # collect new jobs
                    try:
                        item = self._jobs.get_nowait()
                    except queue.Empty:
                        break
                    if item is None:
                        stopping = True
                    else:
                        pending.append(item)
                for w in [w for w in self._workers if w.future is None and not w.proc.is_alive()]:
                    w.proc.join()                             # an idle worker that died: replace it
                    w.conn.close()
                    self._workers.remove(w)
                while pending:                                # hand them to idle workers
                    w = next((w for w in self._workers if w.future is None), None)
                    if w is None and len(self._workers) < self._n:
                        w = _Worker(self._ctx)
                        self._workers.append(w)
                    if w is None:
                        break
                    f, job = pending.pop(0)
                    if not f.set_running_or_notify_cancel():
                        continue
                    try:
                        w.conn.send(job)
                        w.future = f
                    except Exception as e:  # noqa: BLE001 - e.g. an unpicklable argument
                        f.set_exception(e)
                busy = [w for w in self._workers if w.future is not None]
                if stopping and (self._kill or (not pending and not busy)):
                    return
                objs: list[Any] = [self._wake_r]
                for w in busy:
                    objs += [w.conn, w.proc.sentinel]
                wait(objs)
                while self._wake_r.poll():
                    self._wake_r.recv_bytes()
                for w in list(busy):
                    if w.conn.poll():
                        try:
                            status, value = w.conn.recv()
                        except (EOFError, OSError):
                            status, value = None, None
                        if status is not None:
                            f, w.future = w.future, None
                            f.set_exception(value) if status == "err" else f.set_result(value)
                            continue
                    if not w.proc.is_alive():                 # died: fail its task, replace the worker
                        w.proc.join()
                        self.crashes += 1
                        f, w.future = w.future, None
                        f.set_exception(WorkerCrashed(w.proc.exitcode))
                        w.conn.close()
                        self._workers.remove(w)
        finally:
            for w in self._workers:
                if self._kill and w.future is not None:
                    w.proc.kill()
                    continue
                try:
                    w.conn.send(None)
                except OSError:
                    pass
            for w in self._workers:
                w.proc.join(timeout=10)
                if w.proc.is_alive():
                    w.proc.kill()
                    w.proc.join()
                if w.future is not None:
                    w.future.set_exception(WorkerCrashed(w.proc.exitcode))
            for f, _ in pending:
                if not f.done():
                    f.cancel()

"""A worker pool that survives its workers: one killed by the OS (OOM killer, kill -9) fails
its own scan and the run goes on; ``multiprocessing.Pool`` would wait for that result forever.

At most ``workers`` tasks are in flight. When a worker dies, ``concurrent.futures`` marks the
whole pool broken without saying whose task killed it, so each task that was in flight is run
again alone in a fresh one-worker pool: the one that dies again is reported dead, the others
get their normal result. Then a fresh pool takes the rest of the queue.
"""
from __future__ import annotations

import multiprocessing as mp
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool


def imap_tolerant(fn: Callable, tasks: Iterable, workers: int, initializer: Callable, initargs: tuple,
                  dead: Callable) -> Iterator:
    """Yield ``fn(task)`` for every task, as they finish (``dead(task)`` for one that killed its
    worker). ``fn`` and ``initializer`` must be importable (spawned processes)."""
    ctx = mp.get_context("spawn")  # a forked child must not inherit the parent's GL/EGL state
    queue = deque(tasks)

    def pool(n: int) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(n, mp_context=ctx, initializer=initializer, initargs=initargs)

    while queue:
        in_flight: dict = {}
        suspects: list = []
        with pool(min(workers, len(queue))) as ex:
            try:
                while queue or in_flight:
                    while queue and len(in_flight) < workers:
                        in_flight[ex.submit(fn, queue[0])] = queue[0]  # raises once broken: keep it queued
                        queue.popleft()
                    done, _ = wait(in_flight, return_when=FIRST_COMPLETED)
                    for f in done:
                        t = in_flight.pop(f)
                        try:
                            r = f.result()
                        except BrokenProcessPool:
                            suspects.append(t)
                            continue
                        yield r
            except BrokenProcessPool:  # raised by submit once broken
                pass
            suspects += list(in_flight.values())
        for t in suspects:
            with pool(1) as alone:
                try:
                    r = alone.submit(fn, t).result()
                except BrokenProcessPool:
                    r = dead(t)
            yield r


def run_tasks(fn: Callable, tasks: list, workers: int, initializer: Callable, initargs: tuple,
              dead: Callable, close: Callable[[], None], on_result: Callable | None = None,
              results: list | None = None, total: int | None = None) -> tuple[list, object]:
    """Run ``fn`` over ``tasks``: here (one worker or one task: ``initializer(*initargs)``, then
    ``close()``) or in :func:`imap_tolerant` (each worker gets ``(*initargs, threads)``, the
    cores shared among them). Results are appended to ``results`` as they finish and passed to
    ``on_result(result, done, total)``; the first with a true ``fatal`` stops the run (tasks in
    flight finish, no new one starts). Returns (results, that fatal result or None)."""
    results = [] if results is None else results
    total = len(tasks) if total is None else total

    def take(r) -> bool:
        results.append(r)
        if on_result:
            on_result(r, len(results), total)
        return bool(getattr(r, "fatal", False))

    if not tasks:
        return results, None
    if workers <= 1 or len(tasks) <= 1:
        initializer(*initargs)
        try:
            for t in tasks:
                r = fn(t)
                if take(r):
                    return results, r
        finally:
            close()
        return results, None
    n = min(workers, len(tasks))
    stream = imap_tolerant(fn, tasks, n, initializer, (*initargs, max(1, (mp.cpu_count() or 1) // n)), dead)
    for r in stream:
        if take(r):
            stream.close()  # waits for the tasks in flight; starts no more
            return results, r
    return results, None

"""Thread pools whose threads all exist from the start.

``ThreadPoolExecutor`` starts a thread only when a task finds none idle, and never stops one: a server's
thread count then grows with its first bursts, and the first requests of a burst pay for thread
creation. :func:`started_pool` creates every thread up front, so the count is fixed for the server's
life (the soak test checks it) and no request waits for a new thread.
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor


def started_pool(workers: int, prefix: str) -> ThreadPoolExecutor:
    """A ``ThreadPoolExecutor`` of ``workers`` threads, every one of them already running."""
    pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix=prefix)
    # Each task holds its thread until all have arrived, so every submit finds no idle thread and starts one.
    barrier = threading.Barrier(workers)
    for f in [pool.submit(barrier.wait) for _ in range(workers)]:
        f.result()
    return pool

"""MicroBatcher rules, with a plain fake model (a function) on a real event loop."""

from __future__ import annotations

import asyncio
import threading
import time

import numpy as np
import pytest

from service.batcher import MicroBatcher
from service.errors import DeadlineExceeded, InferenceError, NotReady, Overloaded
from service.metrics import Metrics


class FakeModel:
    """Echoes each sample's first value as output ``"grasp"``; optional delay, gate and poison value."""

    def __init__(self, delay: float = 0.0, poison: float | None = None) -> None:
        self.delay = delay
        self.poison = poison
        self.batches: list[list[float]] = []
        self.gate = threading.Event()
        self.gate.set()

    def __call__(self, x: np.ndarray) -> dict[str, np.ndarray]:
        self.gate.wait(10)
        if self.delay:
            time.sleep(self.delay)
        vals = [float(v) for v in x[:, 0, 0, 0]]
        self.batches.append(vals)
        if self.poison is not None and self.poison in vals:
            raise RuntimeError("poisoned batch")
        return {"grasp": x[:, 0, 0, :2].copy() * 10}


def sample(v: float) -> np.ndarray:
    return np.full((1, 2, 2), v, np.float32)


def far() -> float:
    return time.monotonic() + 10


async def make(model: FakeModel, **kw: object) -> MicroBatcher:
    args: dict[str, object] = {"max_batch_size": 4, "max_batch_delay_s": 0.05, "max_queue": 16, **kw}
    b = MicroBatcher(model, **args)  # type: ignore[arg-type]
    b.start()
    return b


def test_results_reach_the_right_callers_and_share_batches() -> None:
    async def main() -> None:
        model = FakeModel()
        b = await make(model)
        res = await asyncio.gather(*(b.submit(sample(i), far()) for i in range(10)))
        for i, r in enumerate(res):
            assert r.outputs["grasp"].tolist() == [10.0 * i, 10.0 * i]
        assert [len(x) for x in model.batches] == [4, 4, 2]
        assert sorted(v for bt in model.batches for v in bt) == list(range(10))
        await b.close()

    asyncio.run(main())


def test_delay_counts_from_the_oldest_request() -> None:
    async def main() -> None:
        model = FakeModel()
        b = await make(model, max_batch_delay_s=0.3)
        t0 = time.monotonic()
        first = asyncio.ensure_future(b.submit(sample(1), far()))
        await asyncio.sleep(0.2)
        # Arrives 200 ms after the first: the batch leaves ~300 ms after the *first* (500 ms if counted from it).
        second = asyncio.ensure_future(b.submit(sample(2), far()))
        await asyncio.gather(first, second)
        elapsed = time.monotonic() - t0
        assert model.batches == [[1.0, 2.0]]
        assert 0.29 <= elapsed < 0.45, elapsed
        await b.close()

    asyncio.run(main())


def test_no_wait_when_nothing_is_upstream() -> None:
    async def main() -> None:
        b = await make(FakeModel(), max_batch_delay_s=1.0, upstream=lambda: 0)
        t0 = time.monotonic()
        await b.submit(sample(1), far())
        assert time.monotonic() - t0 < 0.5
        await b.close()

    asyncio.run(main())


def test_full_queue_rejects_at_once_and_one_batch_in_flight() -> None:
    async def main() -> None:
        model = FakeModel()
        model.gate.clear()
        metrics = Metrics()
        b = await make(model, max_batch_size=2, max_batch_delay_s=0.0, max_queue=3, metrics=metrics)
        running = asyncio.ensure_future(b.submit(sample(0), far()))
        await asyncio.sleep(0.05)  # sample 0 is now in flight, blocked on the gate
        queued = [asyncio.ensure_future(b.submit(sample(i), far())) for i in (1, 2, 3)]
        await asyncio.sleep(0.05)
        assert b.depth == 3
        assert metrics.queue_depth._value.get() == 3
        t0 = time.monotonic()
        with pytest.raises(Overloaded):
            await b.submit(sample(9), far())
        assert time.monotonic() - t0 < 0.05
        model.gate.set()
        await asyncio.gather(running, *queued)
        # One batch at a time: the three queued ones ran after the first, in batches of at most 2.
        assert model.batches == [[0.0], [1.0, 2.0], [3.0]]
        await b.close()

    asyncio.run(main())


def test_expired_request_is_dropped_not_run() -> None:
    async def main() -> None:
        model = FakeModel()
        model.gate.clear()
        b = await make(model, max_batch_delay_s=0.0)
        running = asyncio.ensure_future(b.submit(sample(0), far()))
        await asyncio.sleep(0.05)
        doomed = asyncio.ensure_future(b.submit(sample(1), time.monotonic() + 0.05))
        alive = asyncio.ensure_future(b.submit(sample(2), far()))
        await asyncio.sleep(0.15)
        model.gate.set()
        await running
        with pytest.raises(DeadlineExceeded):
            await doomed
        assert (await alive).outputs["grasp"][0] == 20.0
        assert 1.0 not in [v for bt in model.batches for v in bt]
        with pytest.raises(DeadlineExceeded):
            await b.submit(sample(3), time.monotonic() - 1)
        await b.close()

    asyncio.run(main())


def test_inference_error_fails_that_batch_only() -> None:
    async def main() -> None:
        model = FakeModel(poison=5.0)
        b = await make(model, max_batch_size=2, max_batch_delay_s=0.05)
        bad = await asyncio.gather(b.submit(sample(5), far()), b.submit(sample(6), far()), return_exceptions=True)
        assert all(isinstance(r, InferenceError) for r in bad)
        good = await asyncio.gather(b.submit(sample(7), far()), b.submit(sample(8), far()))
        assert [r.outputs["grasp"][0] for r in good] == [70.0, 80.0]
        await b.close()

    asyncio.run(main())


def test_cancelled_caller_is_harmless() -> None:
    async def main() -> None:
        model = FakeModel(delay=0.05)
        b = await make(model, max_batch_size=4, max_batch_delay_s=0.02)
        quitter = asyncio.ensure_future(b.submit(sample(1), far()))
        stayer = asyncio.ensure_future(b.submit(sample(2), far()))
        await asyncio.sleep(0.03)  # both are in the batch now, inference running
        quitter.cancel()
        assert (await stayer).outputs["grasp"][0] == 20.0
        # Cancelled while still queued: never run.
        model.gate.clear()
        blocker = asyncio.ensure_future(b.submit(sample(3), far()))
        await asyncio.sleep(0.05)
        queued = asyncio.ensure_future(b.submit(sample(4), far()))
        await asyncio.sleep(0.01)
        queued.cancel()
        model.gate.set()
        await blocker
        assert (await b.submit(sample(5), far())).outputs["grasp"][0] == 50.0
        assert 4.0 not in [v for bt in model.batches for v in bt]
        await b.close()

    asyncio.run(main())


def test_close_fails_queued_requests_and_refuses_new_ones() -> None:
    async def main() -> None:
        model = FakeModel()
        model.gate.clear()
        b = await make(model, max_batch_delay_s=0.0, max_batch_size=1)
        first = asyncio.ensure_future(b.submit(sample(1), far()))
        await asyncio.sleep(0.05)
        waiting = asyncio.ensure_future(b.submit(sample(2), far()))
        await asyncio.sleep(0.01)
        model.gate.set()
        await first
        await b.close()
        assert waiting.done()
        if not waiting.cancelled() and waiting.exception() is not None:
            assert isinstance(waiting.exception(), NotReady)
        with pytest.raises(NotReady):
            await b.submit(sample(3), far())

    asyncio.run(main())


def test_inline_fast_path_only_when_idle_and_requests_accumulate_behind_it() -> None:
    async def main() -> None:
        model = FakeModel()
        b = await make(model, max_batch_size=8, max_batch_delay_s=0.0)
        loop = asyncio.get_running_loop()
        # Idle: runs at once, in the calling (worker) thread, as a batch of one.
        res = await loop.run_in_executor(None, b.try_inline, sample(1), far())
        assert res is not None and res.batch_size == 1 and res.outputs["grasp"][0] == 10.0
        # While an inline run holds the model, submitted requests wait and then go as one batch.
        model.gate.clear()
        inline = loop.run_in_executor(None, b.try_inline, sample(2), far())
        await asyncio.sleep(0.05)
        queued = [asyncio.ensure_future(b.submit(sample(v), far())) for v in (3, 4, 5)]
        await asyncio.sleep(0.05)
        assert b.depth == 3
        # Busy (the model is held): the fast path declines instead of waiting.
        assert await loop.run_in_executor(None, b.try_inline, sample(6), far()) is None
        model.gate.set()
        assert (await inline) is not None
        await asyncio.gather(*queued)
        assert model.batches[-2:] == [[2.0], [3.0, 4.0, 5.0]]
        # Something queued: the fast path declines (queued requests go first).
        model.gate.clear()
        held = asyncio.ensure_future(b.submit(sample(7), far()))
        await asyncio.sleep(0.05)
        waiting = asyncio.ensure_future(b.submit(sample(8), far()))
        await asyncio.sleep(0.01)
        assert await loop.run_in_executor(None, b.try_inline, sample(9), far()) is None
        model.gate.set()
        await asyncio.gather(held, waiting)
        await b.close()

    asyncio.run(main())

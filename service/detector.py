"""The served inference pipeline, one for HTTP and gRPC:

    decode -> preprocess -> batch -> read out grasps -> map to the sent image's pixels (-> 3-D pose)

:class:`Detector` runs the pure steps of :mod:`service.inputs` and :mod:`service.postprocess` for the
servers: decoding and preprocessing on a thread pool (both cores work), inference through the
:class:`MicroBatcher`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from service.arrays import F32, U8
from service.batcher import BatchResult, MicroBatcher
from service.card import ModelCard
from service.depth import StoredDepth
from service.errors import BadInput, DeadlineExceeded, NotReady, Overloaded, ReloadFailed
from service.geometry import FloatArray
from service.inputs import check_depth_sent, check_pair, decode_rgb_in, decode_stored, depth_half
from service.metrics import Metrics
from service.pools import started_pool
from service.postprocess import grasp_poses
from service.preprocess import (
    CropBox,
    PreprocessSpec,
    center_crop_box,
    combine_channels,
    crop_rgb,
    normalize,
    preprocess,
)
from service.region import RegionBox, check_roi_allowed, region_box, region_input  # roi
from service.region_readout import read_out
from service.runtime import ModelLoadError, OnnxRuntime, Runtime
from service.settings import Settings
from service.wire import Detection, ImageIn, Options, Pose

log = logging.getLogger("service.detector")
T = TypeVar("T")


@dataclass
class _Ranked:
    params: FloatArray
    scores: FloatArray
    categories: list[tuple[str, float]]
    poses: list[Pose | None] | None
    seconds: float
    grasp_categories: list[tuple[str, float]] | None = None  # roi


@dataclass
class _Prepared:
    tensor: F32
    box: CropBox | RegionBox  # roi: a RegionBox for a region or the whole frame
    depth: StoredDepth | F32
    decode_s: float
    preprocess_s: float
    started: float  # perf_counter() when the pool thread took it up, and when it handed it back
    finished: float = 0.0
    rgb: U8 | None = None  # kept for the caller (Detector.detect keep_image)
    result: BatchResult | None = None  # set when the model already ran inline (see MicroBatcher.try_inline)
    ranked: _Ranked | None = None  # and then its grasps too, in the same thread


def _before_deadline(deadline: float, fn: Callable[..., T], *args: Any) -> T:
    if time.monotonic() >= deadline:
        # Waited too long for a thread: running now would only spend CPU that fresh requests need.
        raise DeadlineExceeded("the request deadline passed before its work could start")
    return fn(*args)


class Detector:
    """Decode + preprocess on a thread pool, inference through a :class:`MicroBatcher`, postprocess.

    ``start()`` must run inside the serving event loop; warm-up runs in the
    background and :attr:`ready` turns true after it.
    """

    def __init__(
        self,
        runtime: Runtime,
        settings: Settings,
        metrics: Metrics | None = None,
        loader: Callable[[], Runtime] | None = None,
    ) -> None:
        self.runtime = runtime
        self.settings = settings
        # Builds the model for a reload; by default the configured file, the only path ever read.
        self._loader = loader or (lambda: OnnxRuntime(settings.model, settings))
        self._reload_lock = asyncio.Lock()
        self.reloads = 0
        self.metrics = metrics or Metrics()
        self._workers = settings.cpu_threads(settings.preprocess_workers)
        self._pool = started_pool(self._workers, "preprocess")
        # Ranking and poses after a batch: their own threads, so that a finished inference does not queue
        # behind every decode waiting for the pool (the event loop does none of it).
        self._post_pool = started_pool(self._workers, "postprocess")
        # A frame's depth half beside its colour half (Detector._prepare_split), while decode threads are idle.
        self._depth_pool = started_pool(self._workers, "depth") if settings.split_decode and self._workers > 1 else None
        self._upstream = 0
        self._side = 0  # other work of admitted requests on the pool (Detector.offload)
        self.batcher = MicroBatcher(
            runtime.predict,
            max_batch_size=settings.max_batch_size,
            max_batch_delay_s=settings.max_batch_delay_ms / 1000.0,
            # admit() lets in at most max_queue waiting plus one per decode thread, so every admitted request
            # fits here: an admitted request is never refused later. The bound stays as a backstop.
            max_queue=settings.max_queue + self._workers,
            metrics=self.metrics,
            upstream=lambda: self._upstream,
            stall_s=settings.inference_stall_s,
            lanes=settings.inference_lanes,
        )
        self._ready = asyncio.Event()
        self.warmup_error: BaseException | None = None
        self._draining = False
        self._warmup: asyncio.Task[None] | None = None
        self._set_model_info()

    @property
    def card(self) -> ModelCard:
        return self.runtime.card

    def _set_model_info(self) -> None:
        self.metrics.model_info.info(
            {
                "name": self.card.name,
                "version": self.card.version,
                "head": self.card.head,
                "precision": self.card.onnx.precision,
                "backbone": self.card.backbone,
            }
        )

    async def reload(self) -> ModelCard:
        """Load the configured model again, warm it, then swap it in; on any failure keep serving the old one.

        The swap is one assignment: a request uses the runtime it started with
        from preprocessing to ranking, and a batch only holds requests of one
        runtime (:class:`MicroBatcher`), so no request sees half of each model.
        Raises :class:`ReloadFailed` (the old model still serves).
        """
        async with self._reload_lock:
            loop = asyncio.get_running_loop()
            try:
                new = await loop.run_in_executor(None, self._loader)
                s = new.spec
                for n in sorted({1, self.settings.max_batch_size}):
                    x = np.zeros((n, s.channels, s.input_size, s.input_size), np.float32)
                    await loop.run_in_executor(None, new.predict, x)
                if (alone := getattr(new, "predict_alone", None)) is not None:
                    await loop.run_in_executor(None, alone, np.zeros((1, *x.shape[1:]), np.float32))
            except ModelLoadError as exc:
                log.error("reload failed, still serving %s %s: %s", self.card.name, self.card.version, exc)
                raise ReloadFailed(f"reload failed, still serving the previous model: {exc}") from None
            except Exception as exc:
                log.exception("reload failed while warming up the new model")
                raise ReloadFailed(
                    f"reload failed, still serving the previous model: warm-up raised {type(exc).__name__}"
                ) from None
            old = self.card
            self.runtime = new
            self.reloads += 1
            self._set_model_info()
            log.info("reloaded: %s %s -> %s %s", old.name, old.version, new.card.name, new.card.version)
            return new.card

    @property
    def ready(self) -> bool:
        return self._ready.is_set() and not self._draining and self.batcher.healthy

    async def start(self) -> None:
        self.batcher.start()
        self._warmup = asyncio.get_running_loop().create_task(self._warm())

    async def wait_ready(self) -> None:
        """Return once warm-up has ended, well or not (:attr:`ready` says which)."""
        if self._warmup is not None:
            await asyncio.wait({self._warmup})

    async def _warm(self) -> None:
        sizes = tuple(sorted({1, self.settings.max_batch_size}))
        s = self.runtime.spec
        loop = asyncio.get_running_loop()
        try:
            for n in sizes:
                x = np.zeros((n, s.channels, s.input_size, s.input_size), np.float32)
                await loop.run_in_executor(self._pool, self.runtime.predict, x)
            if (alone := getattr(self.runtime, "predict_alone", None)) is not None:
                await loop.run_in_executor(self._pool, alone, np.zeros((1, *x.shape[1:]), np.float32))
        except Exception as exc:
            # Readiness stays false; without this line nothing would say why.
            self.warmup_error = exc
            log.error("warm-up of %s %s failed, not ready: %r", self.card.name, self.card.version, exc, exc_info=exc)
            return
        log.info("model %s %s warmed up at batch sizes %s", self.card.name, self.card.version, sizes)
        self._ready.set()

    def drain(self) -> None:
        """Stop admitting new requests (``/readyz`` turns false); admitted ones still finish."""
        self._draining = True

    async def close(self) -> None:
        self._draining = True
        if self._warmup is not None and not self._warmup.done():
            self._warmup.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._warmup
        await self.batcher.close()
        self._pool.shutdown(wait=False, cancel_futures=True)
        self._post_pool.shutdown(wait=False, cancel_futures=True)
        if self._depth_pool is not None:
            self._depth_pool.shutdown(wait=False, cancel_futures=True)

    def deadline(self, client_remaining_s: float | None = None, arrived: float | None = None) -> float:
        """Absolute deadline (``time.monotonic()``) for a request that arrived at ``arrived`` (default: now).

        HTTP passes the time its first byte was seen, so reading a slow body counts against the deadline.
        """
        now = time.monotonic()
        start = now if arrived is None else min(arrived, now)
        deadline = start + self.settings.request_timeout_ms / 1000.0
        if client_remaining_s is not None:
            deadline = min(deadline, now + client_remaining_s)
        return deadline

    @property
    def waiting(self) -> int:
        """Requests admitted and not yet being worked on: waiting for a decode thread or for inference."""
        return max(0, self._upstream + self._side - self._workers) + self.batcher.depth

    async def offload(self, fn: Callable[..., T], *args: Any, deadline: float) -> T:
        """``fn(*args)`` on the decode pool, counted by :meth:`admit` as waiting work, at most until ``deadline``.

        For the CPU-bound steps of a request outside :meth:`detect` (parsing a JSON body, a depth preview,
        drawing a result), so that they share the pool, the admission and the deadline of detection and
        never run on the event loop. Raises :class:`DeadlineExceeded` past the deadline.
        """
        try:
            return await self._on_pool("_side", deadline, _before_deadline, deadline, fn, *args)  # type: ignore[no-any-return]
        except TimeoutError:
            raise DeadlineExceeded("the request deadline passed before its work finished") from None

    async def _on_pool(self, counter: str, deadline: float, fn: Callable[..., Any], *args: Any) -> Any:
        """``fn(*args)`` on the decode pool, waited for at most until ``deadline`` (``TimeoutError``).

        ``counter`` (``_upstream`` or ``_side``) counts the job from submission until its thread is done with
        it, not until its caller stops waiting: a job that outlives its caller (a wedged model) still
        occupies a thread, and admission must keep seeing it.
        """
        loop = asyncio.get_running_loop()
        setattr(self, counter, getattr(self, counter) + 1)

        def uncount() -> None:
            setattr(self, counter, getattr(self, counter) - 1)

        def done(_: object) -> None:
            with contextlib.suppress(RuntimeError):  # the loop is closed: nothing is counted any more
                loop.call_soon_threadsafe(uncount)

        try:
            job = self._pool.submit(fn, *args)
        except BaseException:
            uncount()
            raise
        # Added before wrap_future's own callback, so the count drops before the caller resumes (the batcher
        # reads it to decide whether anything is still being decoded).
        job.add_done_callback(done)
        return await asyncio.wait_for(asyncio.wrap_future(job), max(0.0, deadline - time.monotonic()))

    def admit(self) -> None:
        """Raise :class:`Overloaded` when ``max_queue`` requests are already waiting.

        ``max_queue`` bounds all waiting work, not only the inference queue: without this, the decode pool's
        own (unbounded) queue grows under overload and requests time out after waiting instead of being
        refused. The HTTP handler calls it before reading the body too, so that a refusal costs no parsing.
        """
        if self._draining:
            raise NotReady("the server is shutting down")
        if self.waiting >= self.settings.max_queue:
            raise Overloaded(f"server is at capacity ({self.settings.max_queue} requests waiting); retry later")

    def check_top_k(self, top_k: int) -> int:
        if not 1 <= top_k <= self.settings.max_top_k:
            raise BadInput(f"top_k must be between 1 and {self.settings.max_top_k}, got {top_k}")
        return top_k

    def _prepare(
        self, rgb: ImageIn, depth: ImageIn | None, opts: Options, deadline: float, rt: Runtime, keep_image: bool
    ) -> _Prepared:
        # Runs on a pool thread.
        if time.monotonic() >= deadline:
            # Waited too long for a decode thread: decoding now would only spend CPU that fresh requests need.
            raise DeadlineExceeded("the request deadline passed before decoding")
        t0 = time.perf_counter()
        depth_a: StoredDepth | F32
        box: CropBox | RegionBox
        if opts.roi is not None:  # roi: the region at the default crop's scale, padded to the stride
            rgb_a, depth_a = decode_stored(rgb, depth, opts.depth_scale, self.settings.max_image_pixels)
            t1 = time.perf_counter()
            box = region_box(opts.roi, rgb_a.shape[0], rgb_a.shape[1], rt.spec, self.settings.max_image_pixels)
            tensor, box = region_input(rgb_a, depth_a, box, rt.spec)
        elif depth is not None and self._depth_pool is not None and self._upstream < self._workers:
            tensor, box, rgb_a, depth_a, t1 = self._prepare_split(rgb, depth, opts.depth_scale, rt.spec)
        else:
            rgb_a, depth_a = decode_stored(rgb, depth, opts.depth_scale, self.settings.max_image_pixels)
            t1 = time.perf_counter()
            tensor, box = preprocess(rgb_a, depth_a, rt.spec)
        t2 = time.perf_counter()
        prep = _Prepared(tensor, box, depth_a, t1 - t0, t2 - t1, started=t0, rgb=rgb_a if keep_image else None)
        # No more requests in the pipeline than lanes (and none queued: try_inline checks): nothing to batch
        # with, so run the model here rather than hand over to the batcher's thread and back.
        if self._upstream <= self.batcher.lanes:
            prep.result = self.batcher.try_inline(tensor, deadline, rt.predict, getattr(rt, "predict_alone", None))
            if prep.result is not None:
                prep.ranked = self._rank(prep.result, prep, opts, rt, depth is not None)
        prep.finished = time.perf_counter()
        return prep

    def _prepare_split(
        self, rgb: ImageIn, depth: ImageIn, depth_scale: float | None, spec: PreprocessSpec
    ) -> tuple[F32, CropBox, U8, StoredDepth, float]:
        """:func:`decode_stored` + :func:`preprocess` with the depth half on another thread: the same tensor, the
        same errors in the same order, in the time of the slower half. -> (tensor, box, rgb, depth, decoded at)."""
        assert self._depth_pool is not None
        max_pixels = self.settings.max_image_pixels
        job = self._depth_pool.submit(depth_half, depth, depth_scale, max_pixels, spec)
        try:
            rgb_a = decode_rgb_in(rgb, max_pixels)
        except BaseException:
            job.cancel()
            raise
        rgb_decoded = time.perf_counter()
        box = center_crop_box(rgb_a.shape[0], rgb_a.shape[1], spec)
        rgb_c = crop_rgb(rgb_a, box, spec)
        depth_s, d8, depth_decoded = job.result()
        check_pair(rgb_a, depth_s, d8 is not None)
        assert d8 is not None  # check_pair refuses a depth without a valid pixel
        return normalize(combine_channels(rgb_c, d8, spec), spec), box, rgb_a, depth_s, max(rgb_decoded, depth_decoded)

    @staticmethod
    def _rank(res: BatchResult, prep: _Prepared, opts: Options, rt: Runtime, depth_used: bool) -> _Ranked:
        # Runs on a pool thread: a dense head's decoding (local maxima, NMS) is milliseconds of numpy.
        t0 = time.perf_counter()
        # roi: read_out is rank() for the default crop, plus regions and per-grasp categories
        out = read_out(res.outputs, prep.box, rt.card, opts.top_k)
        params, scores, cats = out.params, out.scores, out.categories
        poses: list[Pose | None] | None = None
        if opts.camera is not None:
            # Without depth there is nothing to back-project: every pose is null, not a guess.
            if depth_used:
                d = prep.depth
                metres = d.metres() if isinstance(d, StoredDepth) else d
                poses = grasp_poses(params, metres, opts.camera, opts.frame_id)
            else:
                poses = [None] * len(params)
        return _Ranked(params, scores, cats, poses, time.perf_counter() - t0, out.grasp_categories)

    async def detect(
        self, rgb: ImageIn, depth: ImageIn | None, opts: Options, deadline: float, keep_image: bool = False
    ) -> Detection:
        """The whole pipeline for one request; raises :class:`service.errors.ServiceError` subclasses.

        ``depth=None``: none was sent; allowed when the model's card says ``"depth": "optional"``
        (the answer then has ``depth_used`` false and no poses), else :class:`BadInput`.
        ``keep_image``: the decoded RGB comes back in :attr:`Detection.image` (to draw on it).
        """
        if self._draining:
            raise NotReady("the server is shutting down")
        if not self._ready.is_set():
            if self.warmup_error is not None:
                raise NotReady("the model failed to warm up (see the server log)")
            raise NotReady("the model is still warming up")
        self.check_top_k(opts.top_k)
        self.admit()
        self.metrics.inflight.inc()
        try:
            return await self._detect(rgb, depth, opts, deadline, keep_image)
        finally:
            self.metrics.inflight.dec()

    async def _detect(
        self, rgb: ImageIn, depth: ImageIn | None, opts: Options, deadline: float, keep_image: bool
    ) -> Detection:
        t_start = time.perf_counter()
        rt = self.runtime  # this request's model from start to end, whatever a reload does meanwhile
        depth_used = depth is not None
        check_depth_sent(rt.card, depth_used)
        check_roi_allowed(opts.roi, rt.card.name, rt.card.version, rt.card.regions)  # roi
        loop = asyncio.get_running_loop()
        try:
            # At most until the deadline: the model may run inline in that thread (and a session can wedge).
            prep = await self._on_pool("_upstream", deadline, self._prepare, rgb, depth, opts, deadline, rt, keep_image)
        except TimeoutError:
            raise DeadlineExceeded("the request deadline passed before decoding and inference finished") from None
        t_back = time.perf_counter()
        # Thread hand-offs: waiting for a pool thread, and for the event loop to take the result back.
        handoff = (prep.started - t_start) + (t_back - prep.finished)
        res = prep.result or await self.batcher.submit(prep.tensor, deadline, rt.predict)
        ranked = prep.ranked
        if ranked is None:
            t_post = time.perf_counter()
            ranked = await loop.run_in_executor(self._post_pool, self._rank, res, prep, opts, rt, depth_used)
            handoff += time.perf_counter() - t_post - ranked.seconds
        t_end = time.perf_counter()
        timing_s = {
            "decode": prep.decode_s,
            "preprocess": prep.preprocess_s,
            "queue_wait": res.queue_s,
            "inference": res.inference_s,
            "postprocess": ranked.seconds,
            "handoff": handoff,
        }
        self.metrics.observe_stages(timing_s)
        timing_ms = {k: round(v * 1000.0, 3) for k, v in timing_s.items()}
        timing_ms["total"] = round((t_end - t_start) * 1000.0, 3)
        return Detection(
            params=ranked.params,
            scores=ranked.scores,
            categories=ranked.categories,
            poses=ranked.poses,
            timing_ms=timing_ms,
            model=rt.card,
            depth_used=depth_used,
            image=prep.rgb,
            grasp_categories=ranked.grasp_categories,
        )

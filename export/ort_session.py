"""A plain onnxruntime session for the exporter's own checks (parity, int8 agreement, benchmarks).

``grasp-eval`` and ``grasp-detect`` run models through the service's runtime
(:mod:`service.runtime`); this is only for comparing raw outputs of an ONNX
file against torch at export time, before a card exists.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt
import onnxruntime as ort


def make_session(path: str | Path, threads: int = 2) -> ort.InferenceSession:
    """CPU session with ``threads`` intra-op threads and every graph optimisation."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    return ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])


def run_batched(
    session: ort.InferenceSession, x: npt.NDArray[np.float32], batch_size: int = 16
) -> dict[str, npt.NDArray[np.float32]]:
    """Run ``x`` ``(N, C, S, S)`` in batches; returns every output concatenated, keyed by output name."""
    name = session.get_inputs()[0].name
    outs = [o.name for o in session.get_outputs()]
    parts: dict[str, list[npt.NDArray[np.float32]]] = {o: [] for o in outs}
    for i in range(0, len(x), batch_size):
        res = session.run(outs, {name: np.ascontiguousarray(x[i : i + batch_size], dtype=np.float32)})
        for o, r in zip(outs, res, strict=True):
            parts[o].append(np.asarray(r))
    return {o: np.concatenate(v, axis=0) for o, v in parts.items()}

"""onnxruntime sessions set up the one way carpe uses them: CPU only, fixed threads, sequential."""

from __future__ import annotations

from pathlib import Path

import onnxruntime as ort


def cpu_session(model: Path | bytes, threads: int) -> ort.InferenceSession:
    """A deterministic session: the CPU provider with a fixed intra-op thread count and no inter-op parallelism."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    source = model if isinstance(model, bytes) else str(model)  # a file, or a model built in memory
    return ort.InferenceSession(source, options, providers=["CPUExecutionProvider"])

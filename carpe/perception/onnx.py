"""onnxruntime sessions set up the one way carpe uses them: CPU only, fixed threads, sequential."""

from __future__ import annotations

from pathlib import Path

import onnxruntime as ort


def cpu_session(model_path: Path, threads: int) -> ort.InferenceSession:
    """A deterministic session: the CPU provider with a fixed intra-op thread count and no inter-op parallelism."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return ort.InferenceSession(str(model_path), options, providers=["CPUExecutionProvider"])

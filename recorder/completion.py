"""Every track's embedding in a session, whatever the run's decisions needed (`record.embed_every_track`).

A live run embeds only what its decisions need (`reid.embed_others_every`): the extractor is most of a frame's
time. A session that held only those would serve its own variant alone; any other `reid.*` variant would have to
re-embed the recorded, lossy images. So the recorder embeds the other tracks itself, on its own thread and with an
extractor of its own, off the frame loop.

This is exact only where a crop's embedding does not depend on the crops batched beside it: the int8 extractor
(onnxruntime's int8 kernels, one thread; `tests/test_embed_plan.py`). The torch and ONNX float backends batch
through BLAS, whose sums depend on the batch, so a session of theirs records what was needed and says so.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from carpe.config import PipelineConfig
from carpe.pipeline import FrameResult, Pipeline
from carpe.types import Embeddings

EVERY_TRACK = "every track"  # carpe.session "embedded": a decision-stage replay of any reid variant is exact
NEEDED = "needed"  # only what the recorded decisions needed (or a session from before this was recorded)


def completes(config: PipelineConfig) -> bool:
    """Whether a recording of `config` embeds every track: asked for, not already so, and exact (int8)."""
    return (
        config.record.embed_every_track
        and config.reid.embed_others_every != 0
        and config.extractor.backend == "int8"
        and config.record.image_format != "none"  # a replay's output without images cannot embed: nothing to crop
    )


class TrackCompletion:
    """Embeds the tracks a frame's result lacks, as the pipeline would have (same model, weights, rounding)."""

    def __init__(self, pipeline: Pipeline) -> None:
        from carpe.perception.extractor import build_extractor

        self.config = pipeline.config
        # its own onnxruntime session: the frame loop's is busy with the next frame. Built now, so that the first
        # frame does not wait for it, from the run's extractor settings (their weights file included).
        self.extractor = build_extractor(self.config.extractor)
        self.compacted = pipeline.compacted
        self.embedded = 0  # embeddings computed here (for the summary line)

    def complete(self, result: FrameResult) -> FrameResult:
        """`result` with an embedding of every track (rows in the tracks' order)."""
        if result.swap is not None:  # the frame loop applied these weights before this frame: so do we
            self.extractor.swap_weights(result.swap.checkpoint, result.swap.weights_sha256)
        tracks, have = result.tracks, result.embeddings
        missing = ~np.isin(tracks.ids, have.ids)
        if not missing.any():
            return result
        extra = self.compacted(self.extractor.extract(result.frame, tracks.only(missing)))
        self.embedded += len(extra)
        rows = {int(i): v for i, v in zip(have.ids, have.vectors, strict=True)}
        rows.update((int(i), v) for i, v in zip(extra.ids, extra.vectors, strict=True))
        vectors = np.stack([rows[int(i)] for i in tracks.ids])
        weights = have.weights_hash or extra.weights_hash
        return dataclasses.replace(result, embeddings=Embeddings(have.frame_index, tracks.ids, vectors, weights))

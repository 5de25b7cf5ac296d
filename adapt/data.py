"""Loading harvested crops for training: an index in the main process, JPEG decoding in DataLoader workers.

`adapt_offline` trains on the crops of many harvest folders; decoding all of them first would hold every
crop's pixels in memory for the whole run. Instead:

* `read_index(folder)` reads a harvest's records (`harvest.jsonl`: provenance, label, file name) into
  `CropRef`s, without decoding any image; each record is checked as `read_harvest` would, and each crop file
  must exist and look like a whole JPEG (start and end markers), so that a missing or truncated file is an
  error before the first step;
* the `Memory` (adapt.memory) holds the refs, added in folder then record order, and `plan_batches` draws
  each step's batch from it in the main process with the run's generator, exactly as `sample_batch` on the
  decoded crops would (the draws look only at labels and keys): the same crops in the same order. Each
  `PlannedBatch` carries the generator's state right after its draw, which is what a checkpoint saved after
  that step must hold: batches are drawn ahead of training (prefetch), so the generator itself is ahead;
* `CropImages`, a `torch.utils.data.Dataset` keyed by `PlannedBatch`, decodes the batch's JPEG files with
  `cv2.imread` (as `read_harvest`), in `workers` DataLoader worker processes (0: in the main process), and
  `loaded_batches` turns them, in plan order, into the `Batch` of `Crop`s that `Trainer.step` takes.

Decoding is deterministic and workers run one torch / OpenCV thread, so the worker count never changes a
result. Workers come from a fork server (`_worker_context`), so a script that starts them must guard its
entry point with `if __name__ == "__main__":`. A crop that does not decode comes back as a failure (not a
worker traceback) and is raised in the main process as a `HarvestError` naming the file.
"""

from __future__ import annotations

import contextlib
import copy
import multiprocessing
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from adapt.harvest import Crop, HarvestError, harvest_records
from adapt.memory import Batch, Memory

PREFETCH = 2  # batches in flight per worker (the DataLoader's prefetch_factor)
_JPEG_START, _JPEG_END = b"\xff\xd8\xff", b"\xff\xd9"


@dataclass(frozen=True, eq=False, slots=True)
class CropRef:
    """A crop of a harvest, not decoded: what the Memory needs (label, key) and where its pixels are."""

    index: int  # position in the training set: folder order, then record order
    path: str  # the JPEG file
    record: dict[str, Any]  # the JSON record (`Crop.from_record` reads it; "image" is the file name)
    label: str
    key: tuple[str, int, int]  # as `Crop.key`: (session sha256, frame, track id)


def _check_jpeg(path: Path, where: str) -> None:
    """HarvestError unless `path` exists and starts and ends as a JPEG does (two small reads, no decoding)."""
    try:
        with path.open("rb") as file:
            head = file.read(len(_JPEG_START))
            file.seek(0, 2)
            size = file.tell()
            file.seek(max(0, size - len(_JPEG_END)))
            tail = file.read(len(_JPEG_END))
    except FileNotFoundError:
        raise HarvestError(f"{where}: crop file {path} is missing") from None
    except OSError as error:
        raise HarvestError(f"{where}: crop file {path} cannot be read ({error})") from None
    if head != _JPEG_START or tail != _JPEG_END or size < len(_JPEG_START) + len(_JPEG_END):
        raise HarvestError(f"{where}: crop file {path} is not a whole JPEG (truncated or corrupt)")


def read_index(harvest_dir: str | Path, start: int = 0) -> list[CropRef]:
    """The crops of a written harvest as refs, in record order, numbered from `start`; no image is decoded."""
    refs = []
    for where, crop, record, crop_path in harvest_records(harvest_dir):
        _check_jpeg(crop_path, where)
        refs.append(CropRef(start + len(refs), str(crop_path), record, crop.label, crop.key))
    return refs


@dataclass(frozen=True)
class PlannedBatch:
    """One step's batch, drawn in the main process: which crops (`CropRef.index`), from which stores."""

    step: int
    indices: tuple[int, ...]
    pools: tuple[str, ...]
    rng_state: dict[str, Any]  # the generator's state after this draw: what a checkpoint after this step saves


def plan_batches(
    memory: Memory, rng: np.random.Generator, steps: range, n_target: int, n_distractor: int
) -> Iterator[PlannedBatch]:
    """Each step's batch, drawn lazily (when the DataLoader asks for it) with `memory.sample_batch`."""
    for step in steps:
        batch = memory.sample_batch(n_target, n_distractor, rng=rng)
        indices = tuple(ref.index for ref in batch.crops)
        yield PlannedBatch(step, indices, batch.pools, copy.deepcopy(rng.bit_generator.state))


@dataclass(frozen=True)
class DecodedBatch:
    """A planned batch's images (BGR uint8, in plan order), or the file that did not decode and why."""

    plan: PlannedBatch
    images: tuple[np.ndarray, ...]
    failed: str | None = None  # the file
    why: str = ""


class CropImages(Dataset):
    """Map-style dataset keyed by `PlannedBatch`: decodes the batch's crop files (`cv2.imread`, as `read_harvest`)."""

    def __init__(self, paths: Sequence[str]) -> None:
        self.paths = tuple(paths)  # all a worker needs: file names, not records nor pixels

    def __getitem__(self, plan: PlannedBatch) -> DecodedBatch:
        images = []
        for index in plan.indices:
            path = self.paths[index]
            try:
                image = cv2.imread(path, cv2.IMREAD_COLOR)
            except cv2.error as error:
                return DecodedBatch(plan, (), path, f"OpenCV: {str(error).strip()}")
            if image is None:
                return DecodedBatch(plan, (), path, "cv2.imread read nothing: corrupt, or removed since the start")
            images.append(image)
        return DecodedBatch(plan, tuple(images))


def _as_is(item: DecodedBatch) -> DecodedBatch:
    return item  # no collation: the main process builds the Batch of Crops


def _init_worker(_worker_id: int) -> None:
    torch.set_num_threads(1)
    cv2.setNumThreads(1)


def _worker_context() -> multiprocessing.context.BaseContext:
    """Workers are forked from a fork server that imported this module and started no thread, not from the
    trainer: a fork of a process whose OpenMP / OpenCV thread pools ran can hang in the child (here
    `cv2.setNumThreads` did, in a worker forked from a pytest process). The server starts once per process
    (about the time of importing torch), then each worker is a cheap fork. Where there is no fork server
    (Windows), workers are spawned. Either way a script starting workers needs `if __name__ == "__main__":`."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload([__name__])  # read when the server starts; later calls change nothing
    return context


def _to_batch(decoded: DecodedBatch, refs: Sequence[CropRef]) -> tuple[PlannedBatch, Batch]:
    plan = decoded.plan
    if decoded.failed is not None:
        raise HarvestError(f"crop file {decoded.failed} does not decode ({decoded.why}; drawn for step {plan.step})")
    crops = tuple(
        Crop.from_record(refs[index].record, image) for index, image in zip(plan.indices, decoded.images, strict=True)
    )
    return plan, Batch(crops, plan.pools)


@contextlib.contextmanager
def loaded_batches(
    refs: Sequence[CropRef], plans: Iterable[PlannedBatch], workers: int = 0, seed: int = 0
) -> Iterator[Iterator[tuple[PlannedBatch, Batch]]]:
    """The planned batches decoded, in plan order, as (plan, Batch of Crops): `workers` DataLoader processes
    (persistent, `PREFETCH` batches each in flight), or the main process when 0. The workers are stopped on
    leaving the context. `seed` seeds the loader's own torch generator (the DataLoader draws a base seed from
    it; torch's global generator is left alone)."""
    options: dict[str, Any] = {}
    if workers > 0:
        options = {
            "worker_init_fn": _init_worker,
            "persistent_workers": True,
            "prefetch_factor": PREFETCH,
            "in_order": True,
            "multiprocessing_context": _worker_context(),
        }
    loader = DataLoader(
        CropImages([ref.path for ref in refs]),
        batch_size=None,  # each sampler item (a PlannedBatch) is one whole batch
        sampler=plans,
        collate_fn=_as_is,
        num_workers=workers,
        generator=torch.Generator().manual_seed(seed),
        **options,
    )
    iterator = iter(loader)
    try:
        yield (_to_batch(decoded, refs) for decoded in iterator)
    finally:
        shutdown = getattr(iterator, "_shutdown_workers", None)  # what the iterator's __del__ does
        if shutdown is not None:
            shutdown()

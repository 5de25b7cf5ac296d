"""How well an extractor separates people: ROC-AUC of "same person" from embedding distances.

`embedding_auc(target, other)`: every pair of target embeddings is a positive, every (target, other) pair a
negative; the score of a pair is minus the Euclidean distance of its (given) embeddings; the AUC is the
Mann-Whitney rank formula (ties count one half): the probability that a random target-target pair is closer
than a random target-other pair. 1 = perfectly separated, 0.5 = chance.

`separation_auc(model, target_crops, other_crops)` embeds crops with an OSNet module (the extractor's
preprocessing, L2-normalised as the pipeline does) and scores them so.

* Plasticity: the target against its distractors in frames AFTER the adaptation window (`gt_person_crops`
  with `frames=range(split, n)`, or `split_harvest` on a harvest's own labels).
* Forgetting: people never used for adaptation, each in turn as "target" against all the others, averaged
  (`forgetting_auc`): other people of the session, people of another session, Market-1501 crops. With one
  image per person (the 5 Market-1501 crops) the same-person pairs are views of that image
  (`single_image_views`: flip and shifted crops): a test of invariance, weaker than re-identification.

Usage::

    from adapt.evaluate import PETS_PEOPLE, gt_person_crops, separation_auc, forgetting_auc
    from adapt.checkpoint import load_adapted
    people = gt_person_crops("pets.mcap", "gt.txt", PETS_PEOPLE, frames=range(400, 795))
    target = people.pop("1")
    print(separation_auc(load_adapted("adapted.pt"), target, [c for cs in people.values() for c in cs]))
    print(forgetting_auc(load_adapted("adapted.pt"), people))
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from adapt.harvest import Crop
from adapt.trainer import crops_tensor
from carpe.boxes import box_iou
from carpe.errors import InputError
from carpe.perception.extractor import crop_box
from recorder.session import Session
from recorder.video import ImageReader
from replay.groundtruth import load_mot_gt

# PETS09 S2L1 gt ids that are one person (tests/data README: judged by eye and by two re-ID models, not
# official). Person "1" (ids 1 + 19) is the target of the recorded sessions.
PETS_PEOPLE: dict[str, tuple[int, ...]] = {
    "1": (1, 19),
    "2": (2, 13),
    "3": (3, 11),
    "4": (4, 12),
    "5": (5, 9),
    "6": (6, 10),
    "7": (7,),
    "8": (8, 14, 18),
    "15": (15,),
    "16": (16,),
    "17": (17,),
}


# -- AUC --------------------------------------------------------------------------------------------------


def auc(positive_scores: Iterable[float], negative_scores: Iterable[float]) -> float:
    """ROC-AUC by the rank formula: (sum of the positives' ranks - P(P+1)/2) / (P N), tied scores sharing
    their average rank (so a positive tied with a negative counts one half)."""
    positive = np.asarray(list(positive_scores), dtype=np.float64)
    negative = np.asarray(list(negative_scores), dtype=np.float64)
    if not len(positive) or not len(negative):
        raise ValueError(f"AUC needs positives and negatives, got {len(positive)} and {len(negative)}")
    scores = np.concatenate([positive, negative])
    if not np.isfinite(scores).all():
        raise ValueError("AUC: scores must be finite")
    _, inverse, counts = np.unique(scores, return_inverse=True, return_counts=True)
    first = np.cumsum(counts) - counts + 1  # 1-based rank of the first element of each tie group
    ranks = (first + (counts - 1) / 2.0)[inverse]
    p, n = len(positive), len(negative)
    return float((ranks[:p].sum() - p * (p + 1) / 2.0) / (p * n))


def pair_scores(target: np.ndarray, other: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(-distance of every target-target pair i < j, -distance of every target-other pair)."""
    target = np.asarray(target, dtype=np.float64)
    other = np.asarray(other, dtype=np.float64)
    if target.ndim != 2 or other.ndim != 2 or target.shape[1] != other.shape[1]:
        raise ValueError(f"embeddings must be N x D with one D, got {target.shape} and {other.shape}")
    tt = np.linalg.norm(target[:, None, :] - target[None, :, :], axis=2)
    to = np.linalg.norm(target[:, None, :] - other[None, :, :], axis=2)
    upper = np.triu_indices(len(target), k=1)
    return -tt[upper], -to.ravel()


def embedding_auc(target: np.ndarray, other: np.ndarray) -> float:
    """AUC of target-target pairs (positives) against target-other pairs (negatives), score = -distance.
    Needs at least 2 target rows and 1 other row."""
    if len(target) < 2 or len(other) < 1:
        raise ValueError(f"embedding_auc needs >= 2 target and >= 1 other embedding, got {len(target)}, {len(other)}")
    return auc(*pair_scores(target, other))


# -- embeddings -------------------------------------------------------------------------------------------


def embed(model: nn.Module, crops: Sequence[Crop | np.ndarray], batch_size: int = 32) -> np.ndarray:
    """L2-normalised embeddings (N x 512, float32) of BGR crops of any size, in eval mode and no grad."""
    if model.training:
        raise ValueError("embed: the model is in train mode; call .eval() (BatchNorm must use its running statistics)")
    out = []
    with torch.inference_mode():
        for start in range(0, len(crops), batch_size):
            features = model.features(crops_tensor(crops[start : start + batch_size]))
            out.append(F.normalize(features, dim=1).numpy())
    return np.concatenate(out).astype(np.float32) if out else np.zeros((0, 512), np.float32)


def separation_auc(model: nn.Module, target_crops: Sequence, other_crops: Sequence) -> float:
    """`embedding_auc` of the model's normalised embeddings of the two crop sets."""
    return embedding_auc(embed(model, target_crops), embed(model, other_crops))


def embedding_drift(model: nn.Module, reference: nn.Module, crops: Sequence) -> float:
    """Mean cosine similarity between two models' normalised embeddings of the same crops (1 = unchanged)."""
    return float(np.mean(np.sum(embed(model, crops) * embed(reference, crops), axis=1)))


def per_person_auc(model: nn.Module, person_crops: Mapping[str, Sequence], min_crops: int = 2) -> dict[str, float]:
    """Each person with >= `min_crops` crops as the target against every other person's crops (embedded once)."""
    embedded = {person: embed(model, crops) for person, crops in person_crops.items() if len(crops)}
    return people_auc(embedded, min_crops)


def people_auc(embedded: Mapping[str, np.ndarray], min_crops: int = 2) -> dict[str, float]:
    """`embedding_auc` of each person's embeddings (>= `min_crops` rows) against everybody else's."""
    result = {}
    for person, vectors in embedded.items():
        others = [v for name, v in embedded.items() if name != person]
        if len(vectors) >= max(2, min_crops) and others:
            result[person] = embedding_auc(vectors, np.concatenate(others))
    if not result:
        raise ValueError("per_person_auc: no person has enough crops (or there is only one person)")
    return result


def forgetting_auc(model: nn.Module, person_crops: Mapping[str, Sequence], min_crops: int = 2) -> float:
    """Mean of `per_person_auc`: how well the model tells apart people it was not adapted on."""
    return float(np.mean(list(per_person_auc(model, person_crops, min_crops).values())))


# -- crop sets --------------------------------------------------------------------------------------------


def split_harvest(crops: Iterable[Crop], split_frame: int) -> tuple[list[Crop], list[Crop], list[Crop]]:
    """(crops of frames < split_frame, targets of frames >= split_frame, distractors of frames >= split_frame)."""
    before, targets, distractors = [], [], []
    for crop in crops:
        if crop.frame < split_frame:
            before.append(crop)
        else:
            (targets if crop.label == "target" else distractors).append(crop)
    return before, targets, distractors


def gt_person_crops(
    session: Session | str | Path,
    gt_path: str | Path,
    people: Mapping[str, Sequence[int]],
    frames: range | None = None,
    spacing: int = 5,
    min_height: int = 64,
    min_width: int = 24,
    max_overlap: float = 0.3,
) -> dict[str, list[np.ndarray]]:
    """Crops of each person of a MOT gt file cut from a recorded session's images: {person: [BGR crops]}.

    `people` maps a name to its gt ids (several ids may be one person, `load_mot_gt` frames are 0-based like
    the session's). Kept: frames in `frames` (default all) with frame % spacing == 0, boxes whose crop (the
    pipeline's `crop_box`) is at least min_width x min_height and whose IoU with every other person's box in
    that frame is at most `max_overlap` (no occluded or overlapping people). Deterministic: frames in file
    order, people in the order of `people`.
    """
    session = session if isinstance(session, Session) else Session(session)
    topic = session.image_topic()
    if topic is None:
        raise InputError(f"{session.path} has no images: record with record.image_format=h264, jpeg or raw")
    boxes = {name: load_mot_gt(gt_path, list(ids)) for name, ids in people.items()}
    wanted = {
        f for name in boxes for f in boxes[name] if f % spacing == 0 and (frames is None or f in frames)
    }  # membership only
    width, height = int(session.session["width"]), int(session.session["height"])
    out: dict[str, list[np.ndarray]] = {name: [] for name in people}
    images = ImageReader(session, topic)  # only the wanted frames decode (video: from their keyframe)
    for index, stamp, bundle in session.frames([topic]):
        if index not in wanted or topic not in bundle:
            continue
        here = [(name, np.array(boxes[name][index], dtype=np.float64)) for name in people if index in boxes[name]]
        if not here:
            continue
        image = None
        for row, (name, box) in enumerate(here):
            x1, y1, x2, y2 = crop_box(box, width, height)
            if x2 - x1 < min_width or y2 - y1 < min_height:
                continue
            others = np.array([b for r, (_, b) in enumerate(here) if r != row]).reshape(-1, 4)
            if len(others) and float(box_iou(box, others).max()) > max_overlap:
                continue
            image = images.image(index, stamp, bundle[topic]) if image is None else image
            if image is None:
                break  # video after lost data: this frame has no pixels
            out[name].append(image[y1:y2, x1:x2].copy())
    return out


def single_image_views(image: np.ndarray, shift: float = 0.1) -> list[np.ndarray]:
    """Four views of one person image: itself, mirrored, and two crops trimmed by `shift` of each side
    (top-left kept, bottom-right kept)."""
    h, w = image.shape[:2]
    dy, dx = max(1, round(h * shift)), max(1, round(w * shift))
    return [image, cv2.flip(image, 1), image[: h - dy, : w - dx], image[dy:, dx:]]


def market_person_crops(folder: str | Path) -> dict[str, list[np.ndarray]]:
    """Market-1501 crops of a folder, {id (first 4 digits of the file name): views of its images}."""
    people: dict[str, list[np.ndarray]] = {}
    for path in sorted(Path(folder).glob("*.jpg")):
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise InputError(f"{path} does not decode")
        people.setdefault(path.name[:4], []).extend(single_image_views(image))
    if not people:
        raise InputError(f"no .jpg crops in {folder}")
    return people

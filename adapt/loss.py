"""The fine-tuning loss: a margin-free soft triplet loss on target-vs-distractor batches.

Embeddings are L2-normalised (as the pipeline matches them, `ExtractorConfig.normalize`) and compared
by Euclidean distance d. Only the target crops are anchors: distractors are of several unknown people, so
two distractors are never known to be the same person. For an anchor a the soft-margin (margin-free)
triplet term is log(1 + exp(d(a, p) - d(a, n))) (Hermans et al. 2017, "In defense of the triplet loss"):

* `mining="hard"` (the default, batch-hard): per anchor, p = its farthest other target and n = its nearest
  distractor, averaged over the anchors;
* `mining="all"`: averaged over every (anchor, other target, distractor) triplet of the batch.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from adapt.config import MINING, AdaptError


def pairwise_distances(embeddings: torch.Tensor) -> torch.Tensor:
    """Euclidean distances between L2-normalised rows (clamped away from 0, where sqrt has no gradient)."""
    squared = (2.0 - 2.0 * embeddings @ embeddings.T).clamp_min(1e-12)
    return squared.sqrt()


def soft_triplet_loss(embeddings: torch.Tensor, is_target: torch.Tensor, mining: str = "hard") -> torch.Tensor:
    """The margin-free soft triplet loss of the module docstring; targets are the anchors."""
    if mining not in MINING:
        raise AdaptError(f"mining must be one of {MINING}, got {mining!r}")
    targets = torch.nonzero(is_target).flatten()
    others = torch.nonzero(~is_target).flatten()
    if len(targets) < 2 or len(others) < 1:
        raise AdaptError(f"a batch needs >= 2 targets and >= 1 distractor, got {len(targets)} and {len(others)}")
    distances = pairwise_distances(embeddings)
    d_tt = distances[targets][:, targets]  # anchor x positive (diagonal: the anchor itself)
    d_tn = distances[targets][:, others]  # anchor x negative
    off_diagonal = ~torch.eye(len(targets), dtype=torch.bool)
    if mining == "hard":
        d_ap = d_tt.masked_fill(~off_diagonal, float("-inf")).amax(dim=1)
        d_an = d_tn.amin(dim=1)
        return F.softplus(d_ap - d_an).mean()
    d_ap = d_tt[off_diagonal].view(len(targets), len(targets) - 1)
    return F.softplus(d_ap[:, :, None] - d_tn[:, None, :]).mean()

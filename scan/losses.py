"""SCAN's training losses (paper, "Network Details"): L = L_d + L_o + L_s + L_v.

* L_d: focal loss on the BEV sparse centroid heatmap. The paper says "Focal loss" (Lin et al.); for a
  Gaussian-rendered target the usual form is CenterNet's penalty-reduced pixel-wise focal loss
  (Zhou et al. 2019, alpha = 2, beta = 4, normalised by the number of peaks), used here.
* L_o: L1 on the (x, y) offsets of thing points (background masked out).
* L_s: Lovász-softmax (Berman et al. 2018) + multi-class focal loss (gamma = 2) on point semantics,
  ignoring learning id 0.
* L_v: L1 between softmax(voxel logits) and the soft voxel labels, summed over blocks b2..b4.

Every function takes torch tensors and returns a 0-d tensor that stays connected to its inputs'
graph even when nothing is supervised (an empty mask gives ``0 * sum``), so distributed gradient
reduction always sees every parameter.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "heatmap_focal_loss",
    "offset_l1_loss",
    "semantic_focal_loss",
    "lovasz_grad",
    "lovasz_softmax",
    "voxel_l1_loss",
    "scan_losses",
    "LOSS_TERMS",
]

#: Keys of ``scan_losses``'s result, in logging order ("loss" is the total L).
LOSS_TERMS = ("loss", "heatmap", "offset", "semantic", "semantic_lovasz", "semantic_focal",
              "voxel", "voxel_b2", "voxel_b3", "voxel_b4")

#: CenterNet clamps the sigmoid scores to [1e-4, 1 - 1e-4] so log() stays finite.
_HEAT_EPS = 1e-4


def _zero(*xs: Tensor) -> Tensor:
    """A graph-connected zero."""
    return sum((x.sum() * 0.0 for x in xs), torch.zeros((), device=xs[0].device))


def heatmap_focal_loss(scores: Tensor, target: Tensor, *, alpha: float = 2.0, beta: float = 4.0) -> Tensor:
    """CenterNet's penalty-reduced focal loss.

    scores: float32[M], sigmoid scores in (0, 1) (the model's ``heatmap``); target: float32[M] in
    [0, 1], exactly 1 at the peaks. With p = clamp(scores, 1e-4, 1 - 1e-4):
    ``-(1/P) [sum_peaks (1-p)^α log p + sum_others (1-y)^β p^α log(1-p)]``, P = number of peaks
    (the negative term alone when there is none).
    """
    p = scores.clamp(_HEAT_EPS, 1.0 - _HEAT_EPS)
    pos = target == 1.0
    pos_loss = (torch.log(p) * (1.0 - p) ** alpha)[pos].sum()
    neg_loss = (torch.log(1.0 - p) * p ** alpha * (1.0 - target) ** beta)[~pos].sum()
    num_pos = pos.sum().clamp(min=1).to(p.dtype)
    return -(pos_loss + neg_loss) / num_pos


def offset_l1_loss(pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """L1 on offsets: mean over masked points of |dx| + |dy|, metres.

    pred, target: float32[N, 2]; mask: bool[N] (thing points).
    """
    if not bool(mask.any()):
        return _zero(pred)
    return (pred[mask] - target[mask]).abs().sum(dim=1).mean()


def semantic_focal_loss(logits: Tensor, target: Tensor, *, gamma: float = 2.0) -> Tensor:
    """Multi-class focal loss, mean over labelled points: ``-(1 - p_t)^γ log p_t``.

    logits: float32[N, C], logit k for learning id k + 1; target: int64[N] learning ids 0..C,
    0 ignored.
    """
    keep = target > 0
    if not bool(keep.any()):
        return _zero(logits)
    logp = F.log_softmax(logits[keep], dim=1)
    logp_t = logp.gather(1, (target[keep] - 1).unsqueeze(1)).squeeze(1)
    return (-(1.0 - logp_t.exp()) ** gamma * logp_t).mean()


def lovasz_grad(gt_sorted: Tensor) -> Tensor:
    """Gradient of the Lovász extension of the Jaccard loss along sorted errors (Berman et al., Alg. 1).

    gt_sorted: float[P, ...] foreground indicators (1/0), sorted by decreasing error along dim 0.
    Returns float[P, ...]: ``J(i) - J(i-1)`` with J(i) the Jaccard loss of the first i errors.
    """
    gts = gt_sorted.sum(dim=0)
    intersection = gts - gt_sorted.cumsum(dim=0)
    union = gts + (1.0 - gt_sorted).cumsum(dim=0)
    jaccard = 1.0 - intersection / union
    if gt_sorted.shape[0] > 1:
        jaccard = torch.cat([jaccard[:1], jaccard[1:] - jaccard[:-1]], dim=0)
    return jaccard


def lovasz_softmax(probs: Tensor, target: Tensor) -> Tensor:
    """Lovász-softmax loss over the classes present in the target (Berman et al. 2018).

    probs: float32[N, C] softmax probabilities; target: int64[N] learning ids 0..C, 0 ignored
    (column k is id k + 1). The per-class losses ``<sorted errors, lovasz_grad>`` are computed for
    all classes with one sort over the [N, C] error matrix, then averaged over the present classes.
    """
    keep = target > 0
    if not bool(keep.any()):
        return _zero(probs)
    p = probs[keep]
    fg = F.one_hot(target[keep] - 1, p.shape[1]).to(p.dtype)
    present = fg.sum(dim=0) > 0
    p, fg = p[:, present], fg[:, present]
    errors = (fg - p).abs()
    errors_sorted, perm = torch.sort(errors, dim=0, descending=True)
    fg_sorted = fg.gather(0, perm)
    return (errors_sorted * lovasz_grad(fg_sorted)).sum(dim=0).mean()


def voxel_l1_loss(logits: Tensor, soft: Tensor, mask: Tensor) -> Tensor:
    """L1 between softmax(logits) and soft labels: mean over labelled voxels of the sum over classes.

    logits, soft: float32[M, C]; mask: bool[M]. The per-voxel sum (an L1 distance between two
    distributions, in [0, 2]) rather than a per-element mean keeps the term's scale independent of C.
    """
    if not bool(mask.any()):
        return _zero(logits)
    return (F.softmax(logits[mask], dim=1) - soft[mask]).abs().sum(dim=1).mean()


def scan_losses(outputs: dict[str, Tensor], targets: dict[str, Tensor]) -> dict[str, Tensor]:
    """Every loss term of a batch and their sum ``loss`` = heatmap + offset + semantic + voxel.

    outputs: the model's training outputs (``semantic_logits``, ``offsets``, ``heatmap``,
    ``voxel_logits_b2..b4``); targets: ``scan.data.targets_to_torch`` of ``scan.targets.Targets``
    (keys ``semantic``, ``offsets``, ``offset_mask``, ``heatmap``, ``voxel_soft_{i}``,
    ``voxel_mask_{i}``). Without voxel logits (eval mode) the voxel terms are 0.
    Returns 0-d tensors under the keys of ``LOSS_TERMS``.
    """
    logits = outputs["semantic_logits"]
    out: dict[str, Tensor] = {}
    out["heatmap"] = heatmap_focal_loss(outputs["heatmap"], targets["heatmap"])
    out["offset"] = offset_l1_loss(outputs["offsets"], targets["offsets"], targets["offset_mask"])
    out["semantic_lovasz"] = lovasz_softmax(F.softmax(logits, dim=1), targets["semantic"])
    out["semantic_focal"] = semantic_focal_loss(logits, targets["semantic"])
    out["semantic"] = out["semantic_lovasz"] + out["semantic_focal"]
    voxel = []
    for i in range(3):
        name = f"voxel_logits_b{i + 2}"
        if name in outputs:
            term = voxel_l1_loss(outputs[name], targets[f"voxel_soft_{i}"], targets[f"voxel_mask_{i}"])
        else:
            term = torch.zeros((), device=logits.device)
        out[f"voxel_b{i + 2}"] = term
        voxel.append(term)
    out["voxel"] = voxel[0] + voxel[1] + voxel[2]
    out["loss"] = out["heatmap"] + out["offset"] + out["semantic"] + out["voxel"]
    return {k: out[k] for k in LOSS_TERMS}

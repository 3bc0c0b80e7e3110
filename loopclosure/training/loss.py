"""Truncated Smooth Average Precision (TSAP), the loss MinkUNeXt-SI trains with (spec C.2).

A smooth-AP over the whole batch: for every query, its ``positives_per_query`` closest positives are ranked
against all the batch's positives and negatives with a sigmoid of temperature ``tau`` instead of a step, so
the ranking is differentiable. Elements that are neither positives nor negatives (between the positive and
the non-negative radius) are ignored. The logic follows MinkLoc3Dv2's implementation, with one numerical
guard added: queries without any positive divide by 1 instead of 0, so their (discarded) NaN cannot leak
into the gradient.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

#: The sigmoid's exponent is clamped to this magnitude so exp() never overflows.
EXPONENT_CLAMP = 50.0


def smooth_step(x: torch.Tensor, tau: float) -> torch.Tensor:
    """sigma_tau(x) = 1 / (1 + exp(clamp(-x / tau, -50, 50)))."""
    return 1.0 / (1.0 + torch.exp(torch.clamp(-x / tau, -EXPONENT_CLAMP, EXPONENT_CLAMP)))


def similarity(embeddings: torch.Tensor, kind: str = "euclidean") -> torch.Tensor:
    """(n, n) similarity: negative Euclidean distance (torch.cdist, safe to differentiate at 0) or dot product."""
    if kind == "euclidean":
        return -torch.cdist(embeddings, embeddings)
    if kind == "cosine":
        return embeddings @ embeddings.T
    raise ValueError(f"unknown similarity {kind!r}: expected 'euclidean' or 'cosine'")


@dataclass
class TruncatedSmoothAP:
    """TSAP loss. Call with embeddings (n, d) and boolean masks (n, n); returns (loss, stats).

    Attributes:
        tau: sigmoid temperature (the paper's ``tau1`` = 0.01).
        positives_per_query: how many of each query's most similar positives are ranked (4).
        similarity: ``"euclidean"`` (the paper's) or ``"cosine"``.
    """

    tau: float = 0.01
    positives_per_query: int = 4
    similarity: str = "euclidean"

    def __call__(
        self, embeddings: torch.Tensor, positives_mask: torch.Tensor, negatives_mask: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, float]]:
        n = embeddings.shape[0]
        k = self.positives_per_query
        if n < k:
            raise ValueError(f"TSAP needs a batch of at least positives_per_query={k} elements, got {n}")
        positives_mask = positives_mask.to(embeddings.device, torch.bool)
        negatives_mask = negatives_mask.to(embeddings.device, torch.bool)
        s_qz = similarity(embeddings, self.similarity)

        # The k closest positives of each query; slots past the query's positive count pick arbitrary
        # non-positives and are masked out below.
        s_pos = s_qz.detach().clone().masked_fill_(~positives_mask, float("-inf"))
        closest = torch.topk(s_pos, k=k, dim=1, largest=True, sorted=True).indices  # (n, k)
        n_positives = positives_mask.sum(dim=1)

        # d[q, p, z] = S[q, z] - S[q, p] for each selected positive p.
        s_sig = smooth_step(s_qz.unsqueeze(1) - s_qz.gather(1, closest).unsqueeze(2), self.tau)  # (n, k, n)
        not_self = torch.ones_like(s_sig).scatter_(2, closest.unsqueeze(2), 0.0)
        r_p = 1.0 + (s_sig * positives_mask.unsqueeze(1) * not_self).sum(dim=2)
        r_omega = r_p + (s_sig * negatives_mask.unsqueeze(1)).sum(dim=2)

        valid_slot = (torch.arange(k, device=embeddings.device).unsqueeze(0) < n_positives.unsqueeze(1)).to(r_p.dtype)
        valid_q = n_positives > 0
        ap = (r_p / r_omega * valid_slot).sum(dim=1) / valid_slot.sum(dim=1).clamp(min=1.0)
        if not bool(valid_q.any()):
            raise ValueError("TSAP got a batch in which no element has a positive")
        ap = ap[valid_q]
        loss = 1.0 - ap.mean()
        return loss, self._stats(s_qz.detach(), closest, n_positives, negatives_mask, embeddings, loss, ap)

    @staticmethod
    def _stats(s_qz, closest, n_positives, negatives_mask, embeddings, loss, ap) -> dict[str, float]:
        # Diagnostics of the authors' code: how many negatives outrank the best positive, and the share of
        # queries where at most one does (their "recall@1", <= 1 on purpose).
        best_positive = s_qz.gather(1, closest[:, :1])
        outranking = ((s_qz > best_positive) & negatives_mask).sum(dim=1)[n_positives > 0]
        return {
            "loss": float(loss.detach()),
            "ap": float(ap.detach().mean()),
            "positives_per_query": float(n_positives.float().mean()),
            "best_positive_ranking": float(outranking.float().mean()),
            "recall1": float((outranking <= 1).float().mean()),
            "avg_embedding_norm": float(embeddings.detach().norm(dim=1).mean()),
        }

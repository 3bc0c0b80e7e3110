import math

import numpy as np
import pytest
import torch

from loopclosure.training.loss import TruncatedSmoothAP


def brute_force_tsap(emb: np.ndarray, pos: np.ndarray, neg: np.ndarray, tau: float, k: int) -> float:
    """The definition (spec C.2), written with Python loops and math."""

    def sig(x):
        e = max(-50.0, min(50.0, -x / tau))
        return 1.0 / (1.0 + math.exp(e))

    n = len(emb)
    s = [
        [-math.sqrt(sum((emb[q][d] - emb[z][d]) ** 2 for d in range(emb.shape[1]))) for z in range(n)] for q in range(n)
    ]
    aps = []
    for q in range(n):
        positives = [z for z in range(n) if pos[q][z]]
        if not positives:
            continue
        chosen = sorted(positives, key=lambda z: -s[q][z])[:k]
        ratios = []
        for p in chosen:
            r_p = 1.0 + sum(sig(s[q][z] - s[q][p]) for z in positives if z != p)
            r_omega = r_p + sum(sig(s[q][z] - s[q][p]) for z in range(n) if neg[q][z])
            ratios.append(r_p / r_omega)
        aps.append(sum(ratios) / len(ratios))
    return 1.0 - sum(aps) / len(aps)


def random_case(rng, n, d, p_pos, p_neg):
    emb = rng.normal(size=(n, d))
    pos = rng.uniform(size=(n, n)) < p_pos
    pos = pos | pos.T
    np.fill_diagonal(pos, False)
    neg = (rng.uniform(size=(n, n)) < p_neg) & ~pos
    neg = neg | neg.T
    neg &= ~pos
    np.fill_diagonal(neg, False)
    return emb, pos, neg


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("tau", [0.01, 0.5])
def test_loss_matches_brute_force(seed, tau):
    rng = np.random.default_rng(seed)
    # Sparse positive masks give many queries with fewer than 4 (or no) positives.
    emb, pos, neg = random_case(rng, n=12, d=5, p_pos=0.06 + 0.05 * (seed % 3), p_neg=0.6)
    emb *= 0.05 if tau == 0.01 else 1.0  # small distances so the sigmoid is not saturated everywhere
    counts = pos.sum(axis=1)
    assert (counts < 4).any() and (counts > 0).any()
    loss, stats = TruncatedSmoothAP(tau=tau)(torch.from_numpy(emb), torch.from_numpy(pos), torch.from_numpy(neg))
    expected = brute_force_tsap(emb, pos, neg, tau, 4)
    assert loss.item() == pytest.approx(expected, abs=1e-10)
    assert stats["loss"] == pytest.approx(expected, abs=1e-10)
    assert 0.0 <= stats["recall1"] <= 1.0


def test_gradient_is_finite_with_isolated_queries_and_duplicates():
    emb = torch.zeros(6, 3, dtype=torch.float64)  # identical embeddings: cdist at exactly 0
    emb[3:] += 1.0
    emb.requires_grad_(True)
    pos = torch.zeros(6, 6, dtype=torch.bool)
    pos[0, 1] = pos[1, 0] = True  # element 5 has no positive at all
    neg = ~pos & ~torch.eye(6, dtype=torch.bool)
    loss, _ = TruncatedSmoothAP()(emb, pos, neg)
    loss.backward()
    assert torch.isfinite(emb.grad).all()


def test_perfect_separation_gives_zero_loss():
    emb = torch.tensor([[0.0], [0.001], [10.0], [10.001]], dtype=torch.float64)
    pos = torch.tensor([[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1], [0, 0, 1, 0]], dtype=torch.bool)
    neg = ~pos & ~torch.eye(4, dtype=torch.bool)
    loss, stats = TruncatedSmoothAP()(emb, pos, neg)
    assert loss.item() == pytest.approx(0.0, abs=1e-12)
    assert stats["recall1"] == 1.0 and stats["best_positive_ranking"] == 0.0

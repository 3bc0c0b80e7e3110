"""Norms, activations, linear, concatenation, global pooling and dense conversion against plain references."""

import numpy as np
import pytest
import torch
from _sparse_helpers import random_sites

from loopclosure import sparse as ME


def _tensor(channels=4, seed=0, batch=3):
    coordinates = random_sites(5, batch, 0.2, seed=seed)
    g = torch.Generator().manual_seed(seed)
    return ME.SparseTensor(torch.randn(len(coordinates), channels, generator=g, dtype=torch.float64), coordinates)


@pytest.mark.parametrize("mode", ["avg", "max", "sum", "gem"])
def test_global_pooling_matches_brute_force(mode):
    x = _tensor()
    features = x.F.abs() if mode == "gem" else x.F
    x = x.replace_feature(features)
    pooled = ME.global_pool(x, mode, p=3.0)
    batch = x.C[:, 0].numpy()
    for b in range(3):
        rows = features.numpy()[batch == b]
        expected = {
            "avg": rows.mean(0),
            "max": rows.max(0),
            "sum": rows.sum(0),
            "gem": (np.clip(rows, 1e-6, None) ** 3).mean(0) ** (1 / 3),
        }[mode]
        assert np.allclose(pooled[b].numpy(), expected, atol=1e-12)


def test_global_pooling_modules_and_gem_gradient():
    x = _tensor()
    avg = ME.MinkowskiGlobalAvgPooling()(x)
    assert avg.F.shape == (3, 4) and avg.C[:, 0].tolist() == [0, 1, 2] and (avg.C[:, 1:] == 0).all()
    assert torch.equal(ME.MinkowskiGlobalMaxPooling()(x).F, ME.global_pool(x, "max"))
    assert torch.equal(ME.MinkowskiGlobalSumPooling()(x).F, ME.global_pool(x, "sum"))
    gem = ME.GeMPooling().double()
    small = ME.SparseTensor(x.F[:12].abs().requires_grad_(), x.C[:12])
    assert torch.autograd.gradcheck(lambda f, p: ME.global_pool(small.replace_feature(f), "gem", p=p), (small.F, gem.p))


def test_batch_norm_matches_torch_in_both_modes():
    x = _tensor(channels=5, seed=2)
    ours = ME.MinkowskiBatchNorm(5).double()
    reference = torch.nn.BatchNorm1d(5).double()
    with torch.no_grad():
        for bn in (ours.bn, reference):
            bn.weight.copy_(torch.linspace(0.5, 2.0, 5))
            bn.bias.copy_(torch.linspace(-1.0, 1.0, 5))
    features = x.F.clone().requires_grad_()
    ref_features = x.F.clone().requires_grad_()
    out = ours(x.replace_feature(features)).F
    ref = reference(ref_features)
    assert torch.allclose(out, ref, atol=1e-12)
    (out * torch.arange(5.0, dtype=torch.float64)).sum().backward()
    (ref * torch.arange(5.0, dtype=torch.float64)).sum().backward()
    assert torch.allclose(features.grad, ref_features.grad, atol=1e-12)
    assert torch.allclose(ours.bn.weight.grad, reference.weight.grad, atol=1e-12)
    assert torch.allclose(ours.bn.running_var, reference.running_var, atol=1e-12)
    assert torch.allclose(ours.bn.running_mean, reference.running_mean, atol=1e-12)
    assert int(ours.bn.num_batches_tracked) == 1
    assert set(ours.state_dict()) == {f"bn.{k}" for k in reference.state_dict()}
    ours.eval()
    reference.eval()
    assert torch.allclose(ours(x).F, reference(x.F), atol=1e-12)


def test_layer_norm_activations_linear():
    x = _tensor(channels=6, seed=3)
    ln = ME.MinkowskiLayerNorm(6).double()
    with torch.no_grad():
        ln.weight.uniform_()
        ln.bias.uniform_()
    expected = torch.nn.functional.layer_norm(x.F, (6,), ln.weight, ln.bias, eps=1e-6)
    assert torch.allclose(ln(x).F, expected, atol=1e-12)
    assert torch.equal(ME.MinkowskiReLU()(x).F, torch.relu(x.F))
    assert torch.equal(ME.MinkowskiGELU()(x).F, torch.nn.GELU()(x.F))
    linear = ME.MinkowskiLinear(6, 3).double()
    assert torch.allclose(linear(x).F, linear.linear(x.F), atol=1e-12)
    assert set(linear.state_dict()) == {"linear.weight", "linear.bias"}
    rows = ME.SparseTensor(x.F[:8].clone().requires_grad_(), x.C[:8])
    weight, bias = ln.weight.detach().clone().requires_grad_(), ln.bias.detach().clone().requires_grad_()

    def layer_norm(f, w, b):
        return torch.func.functional_call(ln, {"weight": w, "bias": b}, (rows.replace_feature(f),)).F

    assert torch.autograd.gradcheck(layer_norm, (rows.F, weight, bias))


def test_cat_and_arithmetic_keep_the_coordinates():
    x = _tensor(channels=2)
    y = x.replace_feature(x.F * 2)
    both = ME.cat(x, y)
    assert both.coordinate_key == x.coordinate_key and torch.equal(both.F, torch.cat([x.F, 2 * x.F], 1))
    assert torch.equal((x + y).F, 3 * x.F) and (x + y).coordinate_key == x.coordinate_key


def test_dense_round_trip():
    x = _tensor(channels=3, seed=4)
    dense, min_coordinate, stride = x.dense()
    assert dense.shape[:2] == (3, 3) and stride == (1, 1, 1)
    back = ME.SparseTensor.from_dense(dense, min_coordinate=min_coordinate)
    original = {tuple(c): f for c, f in zip(x.C.tolist(), x.F.tolist(), strict=True)}
    assert {tuple(c): f for c, f in zip(back.C.tolist(), back.F.tolist(), strict=True)} == original


def test_decomposed_features_per_batch_element():
    x = _tensor(channels=2, seed=5)
    parts = x.decomposed_features
    assert len(parts) == 3
    for b, part in enumerate(parts):
        assert torch.equal(part, x.F[x.C[:, 0] == b])

import copy

import pytest
import torch
from _training_toy import ToyPointNet, make_chunk, pair_masks, random_clouds

from loopclosure.training.loss import TruncatedSmoothAP
from loopclosure.training.multistage import embed, multistaged_step


def grads(model):
    return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("chunk_size", [2, 4])
def test_multistaged_gradient_equals_single_pass_on_same_chunks(chunk_size):
    torch.manual_seed(0)
    model = ToyPointNet().double()
    reference = copy.deepcopy(model)
    clouds = random_clouds(12, seed=1)
    chunks = [make_chunk(clouds[i : i + chunk_size]) for i in range(0, 12, chunk_size)]
    pos, neg = pair_masks(12)
    loss_fn = TruncatedSmoothAP(tau=0.1)

    loss, _ = multistaged_step(model, chunks, lambda e: loss_fn(e, pos, neg))

    # Reference: one autograd graph over all chunks (BatchNorm sees the same chunks).
    reference.train()
    emb = torch.cat([embed(reference, c) for c in chunks])
    ref_loss, _ = loss_fn(emb, pos, neg)
    ref_loss.backward()
    got, want = grads(model), grads(reference)
    assert got.keys() == want.keys() and "spare.weight" not in got
    assert loss == pytest.approx(ref_loss.item(), abs=1e-12)
    for name in want:
        torch.testing.assert_close(got[name], want[name], rtol=1e-9, atol=1e-12)
    assert any(g.abs().max() > 1e-6 for g in want.values())
    # BatchNorm running stats were updated twice per chunk (stages 1 and 3), as in the authors' code.
    assert model.bn.num_batches_tracked.item() == 2 * len(chunks)


def test_multistaged_without_batchnorm_equals_whole_batch():
    torch.manual_seed(1)
    model = ToyPointNet().double()
    model.bn = torch.nn.Identity()
    reference = copy.deepcopy(model)
    clouds = random_clouds(8, seed=2)
    pos, neg = pair_masks(8)
    loss_fn = TruncatedSmoothAP(tau=0.1)
    multistaged_step(model, [make_chunk(clouds[i : i + 2]) for i in range(0, 8, 2)], lambda e: loss_fn(e, pos, neg))
    loss, _ = loss_fn(embed(reference, make_chunk(clouds)), pos, neg)
    loss.backward()
    for name, want in grads(reference).items():
        torch.testing.assert_close(grads(model)[name], want, rtol=1e-9, atol=1e-12)


def test_optimizer_step_changes_parameters():
    torch.manual_seed(2)
    model = ToyPointNet().double()
    before = copy.deepcopy(model.state_dict())
    clouds = random_clouds(8, seed=3)
    pos, neg = pair_masks(8)
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    multistaged_step(
        model, [make_chunk(clouds[:4]), make_chunk(clouds[4:])], lambda e: TruncatedSmoothAP()(e, pos, neg), opt
    )
    assert not torch.equal(before["lin1.weight"], model.lin1.weight)
    assert torch.equal(before["spare.weight"], model.spare.weight)


def test_single_chunk_batch_gives_the_staged_gradient():
    torch.manual_seed(3)
    model = ToyPointNet().double()
    staged = copy.deepcopy(model)
    clouds = random_clouds(8, seed=4)
    pos, neg = pair_masks(8)
    loss_fn = TruncatedSmoothAP(tau=0.1)

    loss, _ = multistaged_step(model, [make_chunk(clouds)], lambda e: loss_fn(e, pos, neg))
    # Reference: the three stages run by hand on the same chunk.
    staged.train()
    with torch.no_grad():
        emb = embed(staged, make_chunk(clouds))
    emb.requires_grad_(True)
    staged_loss, _ = loss_fn(emb, pos, neg)
    staged_loss.backward()
    embed(staged, make_chunk(clouds)).backward(gradient=emb.grad)

    assert loss == pytest.approx(staged_loss.item(), abs=1e-12)
    for name, want in grads(staged).items():
        torch.testing.assert_close(grads(model)[name], want, rtol=1e-9, atol=1e-12)
    assert model.bn.num_batches_tracked.item() == 1

import copy

import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from _training_toy import ToyPointNet, make_chunk, pair_masks, random_clouds

from loopclosure.training.distributed import DistInfo, local_rows, unwrap, wrap_model
from loopclosure.training.loss import TruncatedSmoothAP
from loopclosure.training.multistage import multistaged_step

N, CHUNK = 8, 2


def step(model, clouds):
    pos, neg = pair_masks(N)
    opt = torch.optim.SGD(model.parameters(), lr=0.5)
    chunks = [make_chunk(clouds[i : i + CHUNK]) for i in range(0, len(clouds), CHUNK)]
    loss, _ = multistaged_step(model, chunks, lambda e: TruncatedSmoothAP(tau=0.1)(e, pos, neg), opt)
    return loss


def worker(rank, world, init_file, out_dir):
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        torch.manual_seed(0)
        model = wrap_model(ToyPointNet().double(), DistInfo(rank=rank, world_size=world))
        clouds = random_clouds(N, seed=5)[local_rows(N, DistInfo(rank=rank, world_size=world))]
        loss = step(model, clouds)
        torch.save({"state": unwrap(model).state_dict(), "loss": loss}, f"{out_dir}/rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def test_two_process_gloo_ddp_matches_one_process(tmp_path):
    mp.spawn(worker, args=(2, str(tmp_path / "init"), str(tmp_path)), nprocs=2, join=True)
    torch.manual_seed(0)
    single = ToyPointNet().double()
    initial = copy.deepcopy(single.state_dict())
    loss = step(single, random_clouds(N, seed=5))
    ranks = [torch.load(tmp_path / f"rank{r}.pt") for r in range(2)]
    for result in ranks:
        assert abs(result["loss"] - loss) < 1e-12  # every rank computed the loss over the global batch
        for name in ("lin1.weight", "lin1.bias", "bn.weight", "lin2.weight", "lin2.bias"):
            torch.testing.assert_close(result["state"][name], single.state_dict()[name], rtol=1e-9, atol=1e-12)
            if name != "lin1.bias":  # BatchNorm right after lin1 cancels its bias gradient
                assert not torch.equal(result["state"][name], initial[name])

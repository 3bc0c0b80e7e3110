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
        # Neither rank tears gloo down while the other still talks to it: a rank that did once aborted the
        # other ("terminate called without an active exception", SIGABRT) on a fresh-clone CI run.
        dist.barrier()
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


def test_torchrun_trains_end_to_end_and_resumes_from_rank_0s_checkpoint(tmp_path):
    """As users launch it: ``torchrun --nproc_per_node 2 -m loopclosure.training CONFIG`` on a tiny config."""
    import os
    import subprocess
    import sys

    import yaml

    worlds = [f"sim:campus?seed=5&sessions=2&session={k}&sensor=vlp16&length_m=60" for k in range(2)]
    config = {
        "seed": 1,
        "epochs": 1,
        "batch_size": 8,
        "chunk_size": 4,
        "val_every": 0,
        "threads": 1,
        "out_dir": str(tmp_path / "run"),
        "data": {"train": worlds, "min_spacing_m": 4.0, "cache_dir": str(tmp_path / "cache")},
        "model": {"width": 0.125, "out_channels": 16, "decoder_stages": 1, "keep_unused": False},
        "preprocess": {"quantization": [1.0, 6.0, 4.0]},
    }
    path = tmp_path / "tiny.yaml"

    def torchrun(epochs: int) -> str:
        path.write_text(yaml.safe_dump({**config, "epochs": epochs}))
        command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
        command += ["-m", "loopclosure.training", str(path)]
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        done = subprocess.run(command, capture_output=True, text=True, env=env, timeout=600)
        assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
        return done.stdout

    first = torchrun(1)
    assert "2 process(es)" in first
    run = tmp_path / "run"
    assert (run / "last.pt").is_file() and (run / "final.pt").is_file()
    rows = (run / "log.csv").read_text().splitlines()
    assert len(rows) == 2  # the header and one epoch: only rank 0 logs
    second = torchrun(2)
    assert "from epoch 1" in second
    assert len((run / "log.csv").read_text().splitlines()) == 3
    from loopclosure.models.checkpoint import load_checkpoint

    assert load_checkpoint(run / "final.pt").header.model.width == 0.125

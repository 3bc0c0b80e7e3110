import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from _processes import wait_until_gone
from _training_toy import FakeSession, ToyPointNet

from loopclosure.training.config import TrainConfig
from loopclosure.training.runner import run_training
from loopclosure.training.trainer import Trainer


def small_config(tmp_path, **changes) -> TrainConfig:
    values = {
        "seed": 3,
        "epochs": 2,
        "batch_size": 12,
        "chunk_size": 4,
        "out_dir": str(tmp_path / "run"),
        "data": {
            "min_spacing_m": 0.0,
            "cache_dir": str(tmp_path / "cache"),
            "test_regions": [{"box": [40, -20, 80, 20]}],
        },
        "preprocess": {"quantization": [1.0, 6.0, 4.0]},
    }
    values.update(changes)
    return TrainConfig.model_validate(values)


def sessions():
    return [FakeSession(k) for k in range(2)]


def toy():
    torch.manual_seed(0)
    return ToyPointNet(dim=8).float()


def test_resume_continues_bit_identically(tmp_path):
    straight = Trainer(small_config(tmp_path / "a"), model=toy(), sequences=sessions(), quiet=True)
    straight.run()
    first = Trainer(small_config(tmp_path / "b"), model=toy(), sequences=sessions(), quiet=True)
    first.run(max_epochs=1)
    assert first.epoch == 1 and (tmp_path / "b" / "run" / "last.pt").is_file()
    resumed = Trainer(small_config(tmp_path / "b"), model=toy(), sequences=sessions(), quiet=True)
    assert resumed.epoch == 1
    resumed.run()
    a, b = straight.model.state_dict(), resumed.model.state_dict()
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key
    assert resumed.scheduler.last_epoch == straight.scheduler.last_epoch == 2
    assert not torch.equal(a["lin1.weight"], toy().state_dict()["lin1.weight"])
    log = (tmp_path / "b" / "run" / "log.csv").read_text().splitlines()
    assert len(log) == 3 and log[0].startswith("epoch,")  # header + one row per epoch across the resume


def test_a_run_stopped_mid_epoch_resumes_from_its_last_step_checkpoint(tmp_path, monkeypatch):
    straight = Trainer(small_config(tmp_path / "a", batch_size=8), model=toy(), sequences=sessions(), quiet=True)
    straight.run()
    steps = len(straight.sampler.batches())
    assert steps >= 4
    config = small_config(tmp_path / "b", batch_size=8, checkpoint_every_steps=2)
    stopped = Trainer(config, model=toy(), sequences=sessions(), quiet=True)
    calls = []
    step = stopped.train_step

    def stop_after_three(batch, index, voxels=None):
        if len(calls) == steps + 3:
            raise KeyboardInterrupt  # a kill in epoch 2 between checkpoints: its step 3 is lost, 1-2 are on disk
        calls.append(index)
        return step(batch, index, voxels)

    monkeypatch.setattr(stopped, "train_step", stop_after_three)
    with pytest.raises(KeyboardInterrupt):
        stopped.run()
    resumed = Trainer(config, model=toy(), sequences=sessions(), quiet=True)
    assert resumed.epoch == 1 and resumed.progress.steps == 2 and len(resumed.progress.losses) == 2
    resumed.run()
    for key, value in straight.model.state_dict().items():
        assert torch.equal(resumed.model.state_dict()[key], value), key
    rows = (tmp_path / "b" / "run" / "log.csv").read_text().splitlines()
    straight_rows = (tmp_path / "a" / "run" / "log.csv").read_text().splitlines()
    loss = rows[0].split(",").index("loss")
    assert [r.split(",")[loss] for r in rows] == [r.split(",")[loss] for r in straight_rows]


def test_warm_start_takes_the_weights_when_there_is_nothing_to_resume(tmp_path):
    from loopclosure.models.checkpoint import save_checkpoint
    from loopclosure.models.minkunext import MinkUNeXt, MinkUNeXtConfig
    from loopclosure.preprocess import PreprocessConfig

    model_config = {"width": 0.125, "out_channels": 16, "decoder_stages": 1, "keep_unused": False}
    source = MinkUNeXt(MinkUNeXtConfig(**model_config), seed=7)
    save_checkpoint(tmp_path / "w.pt", source, PreprocessConfig(), ["vlp16"], "test weights")
    config = small_config(tmp_path, model=model_config, init_weights=str(tmp_path / "w.pt"), epochs=1)
    trainer = Trainer(config, sequences=sessions(), quiet=True)
    for key, value in source.state_dict().items():
        assert torch.equal(trainer.model.state_dict()[key], value), key
    trainer.run()  # leaves last.pt: the next start resumes it instead of warm-starting again
    trained = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    again = Trainer(config, sequences=sessions(), quiet=True)
    assert all(torch.equal(again.model.state_dict()[k], v) for k, v in trained.items())
    wrong = small_config(tmp_path / "c", init_weights=str(tmp_path / "w.pt"))  # full width: no fit
    from odometry.base.errors import WeightsError

    with pytest.raises(WeightsError, match="do not fit"):
        Trainer(wrong, sequences=sessions(), quiet=True)


def test_test_region_elements_are_held_out(tmp_path):
    trainer = Trainer(small_config(tmp_path), model=toy(), sequences=sessions(), quiet=True)
    x, y = trainer.train_set.positions.T
    assert not ((x >= 40 - 10) & (x <= 80 + 10) & (y >= -20 - 10) & (y <= 20 + 10)).any()
    assert trainer.val_set is not None and len(trainer.val_set) > 0


def test_smoke_training_with_compact_minkunext_decreases_the_loss(tmp_path):
    from loopclosure.models.minkunext import MinkUNeXt, MinkUNeXtConfig

    torch.manual_seed(0)
    compact = MinkUNeXtConfig(width=0.125, out_channels=32, decoder_stages=1, keep_unused=False)
    model = MinkUNeXt(compact, seed=0)
    config = small_config(
        tmp_path,
        model=compact.to_dict(),
        epochs=3,
        batch_size=16,
        chunk_size=16,
        val_every=3,
        augment={"enabled": False},
        optim={"lr": 3e-3},
    )
    trainer = Trainer(config, model=model, sequences=[FakeSession(k, frames=8) for k in range(2)], quiet=True)
    results = run_training(trainer)
    losses = [r.loss for r in results]
    assert np.isfinite(losses).all()
    assert losses[-1] < losses[0] - 0.02, losses
    assert (tmp_path / "run" / "final.pt").is_file()
    from loopclosure.models.checkpoint import load_checkpoint

    loaded = load_checkpoint(tmp_path / "run" / "final.pt")
    assert loaded.header.model.width == 0.125 and loaded.header.sensors == ["vlp16"]
    # The loop threshold in the header: the 95 % quantile of the validation true-match distances, brute force.
    emb = trainer.embed_set(trainer.val_batcher)
    xy, session = trainer.val_set.place_positions(), trainer.val_set.session()
    nearest = []
    for i in range(len(emb)):
        for other in set(session) - {session[i]}:
            truth = (session == other) & (np.linalg.norm(xy - xy[i], axis=1) <= config.data.positive_radius_m)
            if truth.any():
                nearest.append(np.linalg.norm(emb[truth] - emb[i], axis=1).min())
    assert len(nearest) > 0
    assert loaded.header.loop_threshold == pytest.approx(np.quantile(nearest, 0.95), rel=1e-6)
    from loopclosure.descriptor import load_descriptor
    from loopclosure.detector import LoopDetector

    descriptor = load_descriptor("minkunext-si", weights=tmp_path / "run" / "final.pt")
    assert LoopDetector(descriptor).threshold == pytest.approx(loaded.header.loop_threshold)
    # The last epoch's state exported with a calibrated threshold is final.pt: the same weights and threshold.
    from loopclosure.training.export import export_weights

    frames = [FakeSession(k, frames=8) for k in range(2)]
    threshold = export_weights(tmp_path / "run" / "last.pt", tmp_path / "w.pt", loop_threshold=True, sequences=frames)
    exported = load_checkpoint(tmp_path / "w.pt")
    assert threshold == exported.header.loop_threshold == loaded.header.loop_threshold
    for key, value in loaded.model.state_dict().items():
        assert torch.equal(exported.model.state_dict()[key], value)
    assert export_weights(tmp_path / "run" / "last.pt", tmp_path / "bare.pt", sequences=frames) is None
    assert load_checkpoint(tmp_path / "bare.pt").header.loop_threshold is None


def test_train_command_reports_a_bad_config(tmp_path):
    from typer.testing import CliRunner

    from loopclosure.cli import app

    bad = tmp_path / "bad.yaml"
    bad.write_text("epochs: 3\nbatch_sise: 16\n")  # misspelt key: strict configs refuse it
    result = CliRunner().invoke(app, ["train", str(bad)])
    assert result.exit_code == 2
    assert "batch_sise" in result.output and str(bad) in result.output


def test_export_weights_from_a_training_checkpoint(tmp_path):
    from loopclosure.models.checkpoint import load_checkpoint
    from loopclosure.models.minkunext import MinkUNeXt, MinkUNeXtConfig
    from loopclosure.training.export import export_weights

    config = small_config(
        tmp_path, model={"width": 0.125, "out_channels": 16, "decoder_stages": 1, "keep_unused": False}
    )
    config.data.train = ["sim:campus?seed=5&sessions=2&session=0&sensor=hdl32"]
    assert config.model == MinkUNeXtConfig(width=0.125, out_channels=16, decoder_stages=1, keep_unused=False)
    model = MinkUNeXt(config.model, seed=1)
    torch.save(
        {"epoch": 1, "model": model.state_dict(), "config": config.model_dump(mode="json")}, tmp_path / "last.pt"
    )
    export_weights(tmp_path / "last.pt", tmp_path / "w.pt")
    loaded = load_checkpoint(tmp_path / "w.pt")
    assert loaded.header.sensors == ["hdl32"] and "1 of 2 epochs" in loaded.header.training_data
    assert loaded.header.preprocess.quantization == (1.0, 6.0, 4.0)
    for key, value in model.state_dict().items():
        assert torch.equal(loaded.model.state_dict()[key], value)


def test_scan_cache_key_follows_the_simulator_render_version(monkeypatch):
    from loopclosure.training.data import _sequence_key
    from odometry.datasets import open_sequence
    from odometry.sim.sequence import SimSequence

    sequence = open_sequence("sim:town?frames=2")
    key = _sequence_key(sequence)
    assert _sequence_key(open_sequence("sim:town?frames=2")) == key  # same URI, same renders: same cache
    monkeypatch.setattr(SimSequence, "render_version", "changed")
    assert _sequence_key(sequence) != key  # old renders are not reused once the simulator changes


def test_a_deadline_stops_after_one_step_with_a_state_that_resumes_exactly(tmp_path):

    straight = Trainer(small_config(tmp_path / "a", batch_size=8), model=toy(), sequences=sessions(), quiet=True)
    straight.run()
    config = small_config(tmp_path / "b", batch_size=8)
    stopped = Trainer(config, model=toy(), sequences=sessions(), quiet=True)
    assert stopped.run(deadline=time.monotonic()) == []
    assert stopped.epoch == 0 and stopped.progress.steps == 1
    resumed = Trainer(config, model=toy(), sequences=sessions(), quiet=True)
    assert resumed.progress.steps == 1
    resumed.run()
    for key, value in straight.model.state_dict().items():
        assert torch.equal(resumed.model.state_dict()[key], value), key


def test_cache_filled_by_worker_processes_equals_the_serial_one(tmp_path):
    from loopclosure.training.data import scan_set
    from odometry.datasets import open_sequence

    uris = ["sim:town?frames=3&sensor=vlp16", "sim:town?frames=2&sensor=vlp16&seed=4"]
    serial = scan_set([open_sequence(u) for u in uris], 0.0, tmp_path / "serial")
    parallel = scan_set([open_sequence(u) for u in uris], 0.0, tmp_path / "parallel")
    counts = []
    serial.fill_cache()
    parallel.fill_cache(counts.append, workers=2)
    assert sorted(counts) == [2, 3]
    for i in range(len(serial)):
        a, b = np.load(serial.cache_path(i)), np.load(parallel.cache_path(i))
        assert np.array_equal(a["points"], b["points"]) and np.array_equal(a["intensity"], b["intensity"])


def test_caching_refuses_to_start_when_the_scans_would_not_leave_the_reserve_free(tmp_path):
    import shutil

    from loopclosure.training.data import scan_set
    from odometry.base.errors import OutputFolderError
    from odometry.datasets import open_sequence

    scans = scan_set([open_sequence("sim:town?frames=4&sensor=vlp16")], 0.0, tmp_path / "cache")
    first_guess = scans.estimated_cache_bytes(range(4))
    with pytest.raises(OutputFolderError, match="4 more scans to cache need about") as refused:
        scans.fill_cache(reserve_bytes=shutil.disk_usage(tmp_path).free)
    assert refused.value.path == str(tmp_path / "cache")
    assert not (tmp_path / "cache").exists()  # nothing rendered, nothing written

    scans.fill_cache()
    written = sum(scans.cache_path(i).stat().st_size for i in range(4))
    # Before any file, every ray returning bounds the size; once cached, their mean size is the estimate.
    assert written < first_guess
    assert scans.estimated_cache_bytes(range(4)) == pytest.approx(written, rel=1e-6)


class _TouchMarker:
    """Unpickling this runs ``touch marker``: what a crafted checkpoint does to a loader that builds objects."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.marker}",))


def test_training_state_reads_back_with_weights_only_and_restores_the_generators(tmp_path):
    import random

    from loopclosure.models.checkpoint import is_training_state
    from loopclosure.training.trainer import rng_states, set_rng_states

    trainer = Trainer(small_config(tmp_path), model=toy(), sequences=sessions(), quiet=True)
    trainer.run(max_epochs=1)
    state = torch.load(tmp_path / "run" / "last.pt", weights_only=True)  # plain data only: no object is built
    assert set(state) == {"epoch", "model", "optimizer", "scheduler", "sampler", "rng", "progress", "config", "header"}
    assert is_training_state(state)
    assert state["header"] == trainer.config.descriptor_header(1)  # what loads last.pt as a descriptor
    # The saved generator states continue exactly as the live ones would have.
    np.random.seed(11)  # noqa: NPY002
    random.seed(12)
    torch.manual_seed(13)
    saved = rng_states()
    expected = (np.random.random(5), random.random(), torch.rand(3))  # noqa: NPY002
    torch.save(saved, tmp_path / "rng.pt")
    np.random.seed(0)  # noqa: NPY002
    random.seed(0)
    torch.manual_seed(0)
    set_rng_states(torch.load(tmp_path / "rng.pt", weights_only=True))
    assert np.array_equal(np.random.random(5), expected[0])  # noqa: NPY002
    assert random.random() == expected[1] and torch.equal(torch.rand(3), expected[2])


@pytest.mark.parametrize("target", ["resume", "export"])
def test_a_crafted_training_checkpoint_runs_no_code(tmp_path, target):
    from loopclosure.training.export import export_weights
    from odometry.base.errors import WeightsError

    marker = tmp_path / "marker"
    last = tmp_path / "run" / "last.pt"
    last.parent.mkdir()
    torch.save({"epoch": 1, "model": _TouchMarker(marker), "config": {}}, last)
    with pytest.raises(WeightsError, match="pickled objects other than tensors") as info:
        if target == "resume":
            Trainer(small_config(tmp_path), model=toy(), sequences=sessions(), quiet=True)
        else:
            export_weights(last, tmp_path / "w.pt")
    assert not marker.exists()
    assert info.value.path == str(last) and "system" in str(info.value)
    assert not (tmp_path / "w.pt").exists()


def test_a_training_checkpoint_of_the_older_format_still_resumes(tmp_path):
    """Before the state became plain numbers, last.pt held numpy's RNG state as (name, uint32 array, ...)."""
    straight = Trainer(small_config(tmp_path / "a"), model=toy(), sequences=sessions(), quiet=True)
    straight.run()
    first = Trainer(small_config(tmp_path / "b"), model=toy(), sequences=sessions(), quiet=True)
    first.run(max_epochs=1)
    last = tmp_path / "b" / "run" / "last.pt"
    state = torch.load(last, weights_only=True)
    numpy_state = state["rng"]["numpy"]
    keys = np.asarray(numpy_state["keys"], dtype=np.uint32)
    legacy = ("MT19937", keys, numpy_state["position"], numpy_state["has_gauss"], numpy_state["cached_gaussian"])
    state["rng"]["numpy"] = legacy
    torch.save(state, last)
    resumed = Trainer(small_config(tmp_path / "b"), model=toy(), sequences=sessions(), quiet=True)
    resumed.run()
    for key, value in straight.model.state_dict().items():
        assert torch.equal(resumed.model.state_dict()[key], value), key


def test_batches_voxelised_by_loader_processes_train_bit_identically(tmp_path):
    inline = Trainer(small_config(tmp_path / "a", epochs=1), model=toy(), sequences=sessions(), quiet=True)
    inline.run()
    config = small_config(
        tmp_path / "b", epochs=1, data={**small_config(tmp_path).data.model_dump(), "loader_workers": 1}
    )
    prefetched = Trainer(config, model=toy(), sequences=sessions(), quiet=True)
    prefetched.run()
    for key, value in inline.model.state_dict().items():
        assert torch.equal(prefetched.model.state_dict()[key], value), key


# Starts a trainer's loader processes, has them voxelise a batch and then busy (an idle pool worker ends anyway
# when its parent's pipe closes), prints their pids and waits to be killed.
LOADERS = """
import sys, time
from pathlib import Path
sys.path.insert(0, sys.argv[1])
from test_trainer import sessions, small_config, toy
from loopclosure.training.trainer import Trainer

if __name__ == "__main__":
    root = Path(sys.argv[2])
    config = small_config(root, data={**small_config(root).data.model_dump(), "loader_workers": 2})
    trainer = Trainer(config, model=toy(), sequences=sessions(), quiet=True)
    trainer.fill_caches()
    batches = trainer.sampler.batches()
    source = trainer.voxel_source()
    next(iter(source.batches([trainer.batch_job(batches[0], 0)])))
    busy = [source._pool.apply_async(time.sleep, (600,)) for _ in range(2)]  # as if voxelising a long batch
    time.sleep(1)
    print("loaders", *(p.pid for p in source._pool._pool), flush=True)
    time.sleep(600)
"""


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="POSIX signals")
def test_loader_processes_end_when_the_training_process_is_killed(tmp_path):
    script = tmp_path / "loaders.py"
    script.write_text(LOADERS)
    here = Path(__file__).resolve().parent
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(here.parents[2]), str(here.parents[1])])}  # repo, tests
    trainer = subprocess.Popen(
        [sys.executable, str(script), str(here), str(tmp_path / "run")], env=env, stdout=subprocess.PIPE, text=True
    )
    try:
        line = next(line for line in trainer.stdout if line.startswith("loaders"))  # past the progress output
        loaders = [int(p) for p in line.split()[1:]]
        assert len(loaders) == 2 and all(Path(f"/proc/{p}").exists() for p in loaders)
    finally:
        trainer.kill()
        trainer.wait()
    assert wait_until_gone(loaders, timeout_s=30.0) == []


def test_a_training_state_loads_as_the_descriptor_it_trains(tmp_path):
    """``last.pt`` given as weights gets the run's preprocessing and sensors, not the authors' (a bare state_dict's)."""
    from loopclosure.descriptor import load_descriptor
    from loopclosure.models.minkunext import MinkUNeXt
    from loopclosure.preprocess import PreprocessConfig
    from loopclosure.training.export import export_weights
    from odometry.base.errors import WeightsError

    config = small_config(
        tmp_path, model={"width": 0.125, "out_channels": 16, "decoder_stages": 1, "keep_unused": False}
    )
    config.data.train = ["sim:campus?seed=5&sessions=2&session=0&sensor=hdl32"]
    model = MinkUNeXt(config.model, seed=1)
    state = {"epoch": 1, "model": model.state_dict(), "config": config.model_dump(mode="json")}
    state.update(optimizer={}, sampler={}, rng={})
    torch.save(state, tmp_path / "old.pt")  # an older trainer's state: no header beside the model
    with pytest.raises(WeightsError, match="export_weights") as info:
        load_descriptor(tmp_path / "old.pt")
    assert info.value.path == str(tmp_path / "old.pt")
    torch.save({**state, "header": config.descriptor_header(1)}, tmp_path / "last.pt")  # as `Trainer.state` writes
    export_weights(tmp_path / "old.pt", tmp_path / "w.pt")
    from_state, exported = load_descriptor(tmp_path / "last.pt"), load_descriptor(tmp_path / "w.pt")
    assert from_state.preprocess == exported.preprocess == config.preprocessing(shuffle=False)
    assert from_state.preprocess != PreprocessConfig.authors()
    assert from_state.trained_sensors == exported.trained_sensors == ("hdl32",)
    rng = np.random.default_rng(3)
    points = rng.uniform(-30, 30, (5000, 3)) * [1, 1, 0.1]
    intensity = rng.uniform(0, 1, 5000)
    described = [d.describe(points, intensity, "hdl32") for d in (from_state, exported)]
    assert np.array_equal(*described)

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from loopclosure import sparse as ME
from loopclosure.models.checkpoint import load_checkpoint, save_checkpoint
from loopclosure.models.minkunext import MinkUNeXt, MinkUNeXtConfig
from loopclosure.preprocess import PreprocessConfig, preprocess
from odometry.base.errors import WeightsError

# Spec A.7: (in_K, p_K) of block1..block8.
BLOCK_IO = [(32, 32), (32, 64), (64, 128), (128, 256), (320, 192), (256, 192), (160, 128), (160, 128)]


def spec_shapes() -> dict[str, tuple[int, ...]]:
    """The authors' state_dict, written out from the spec's table (not from our model)."""
    shapes: dict[str, tuple[int, ...]] = {}

    def bn(name, c):
        for field in ("weight", "bias", "running_mean", "running_var"):
            shapes[f"{name}.bn.{field}"] = (c,)
        shapes[f"{name}.bn.num_batches_tracked"] = ()

    shapes["conv0p1s1.kernel"] = (125, 1, 32)
    bn("bn0", 32)
    for name, c in [("conv1p1s2", 32), ("conv2p2s2", 32), ("conv3p4s2", 64), ("conv4p8s2", 128)]:
        shapes[f"{name}.kernel"] = (8, c, c)
    for name, c in [("bn1", 32), ("bn2", 32), ("bn3", 64), ("bn4", 128)]:
        bn(name, c)
    for name, cin, cout in [
        ("convtr4p16s2", 256, 192),
        ("convtr5p8s2", 192, 192),
        ("convtr6p4s2", 192, 128),
        ("convtr7p2s2", 128, 128),
    ]:
        shapes[f"{name}.kernel"] = (8, cin, cout)
    for name, c in [("bntr4", 192), ("bntr5", 192), ("bntr6", 128), ("bntr7", 128)]:
        bn(name, c)
    for k, (cin, p) in enumerate(BLOCK_IO, start=1):
        b = f"block{k}.0."
        shapes[b + "conv.kernel"] = (cin, p)
        shapes[b + "pwconv1.kernel"] = (27, p, 4 * p)
        shapes[b + "pwconv2.kernel"] = (27, 4 * p, p)
        for norm, c in [("norm", p), ("norm1", 4 * p), ("norm2", p)]:
            shapes[b + norm + ".weight"] = (c,)
            shapes[b + norm + ".bias"] = (c,)
        if k >= 2:
            shapes[b + "downsample.0.kernel"] = (cin, p)
            bn(b + "downsample.1", p)
    shapes["final.kernel"] = (128, 512)
    shapes["final.bias"] = (1, 512)
    shapes["GeM_pool.p"] = (1,)
    return shapes


def random_me_state_dict(seed=0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    state = {}
    for key, shape in spec_shapes().items():
        if key.endswith("num_batches_tracked"):
            state[key] = torch.tensor(17)
        elif key.endswith("running_var"):
            state[key] = torch.rand(shape, generator=g) + 0.5
        elif key == "GeM_pool.p":
            state[key] = torch.tensor([2.7])
        elif key.endswith(".weight") and ".bn." not in key:  # LayerNorm gains near 1
            state[key] = 1.0 + 0.1 * torch.randn(shape, generator=g)
        else:
            fan = shape[-2] * (shape[0] if len(shape) == 3 else 1) if len(shape) >= 2 else 4
            state[key] = torch.randn(shape, generator=g) / math.sqrt(fan)
    return state


@pytest.fixture(scope="module")
def full_model():
    return MinkUNeXt(seed=0)


@pytest.fixture(scope="module")
def me_checkpoint(tmp_path_factory):
    path = tmp_path_factory.mktemp("me") / "MinkUNeXt_usyd_final.pth"
    state = random_me_state_dict()
    torch.save(state, path)
    return path, state


def tiny_voxels(seed=0, n=600):
    """A small street-like cloud (VLP-16 sized ranges) through the SI preprocessing."""
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0, 2 * np.pi, n)
    rho = rng.uniform(3, 30, n)
    z = rng.uniform(-1.6, 3.0, n)
    points = np.stack([rho * np.cos(theta), rho * np.sin(theta), z], 1)
    return preprocess(points, rng.integers(0, 256, n).astype(float), "vlp16", PreprocessConfig())


def sparse_input(voxels_list):
    coords = ME.batched_coordinates([v.coordinates for v in voxels_list])
    feats = torch.from_numpy(np.concatenate([v.features for v in voxels_list]))
    return ME.SparseTensor(feats, coords)


def test_state_dict_keys_and_shapes_match_the_spec(full_model):
    expected = spec_shapes()
    assert len(expected) == 171
    got = {k: tuple(v.shape) for k, v in full_model.state_dict().items()}
    assert set(got) == set(expected)
    assert got == expected


def test_parameter_counts_match_the_spec(full_model):
    assert sum(p.numel() for p in full_model.parameters()) == 43_477_473
    per_module = {name: sum(p.numel() for p in m.parameters()) for name, m in full_model.named_children()}
    unused = per_module["convtr7p2s2"] + per_module["bntr7"] + per_module["block8"]
    assert unused == 3_713_024
    assert per_module["block4"] == 14_224_896 and per_module["block5"] == 8_088_192
    assert per_module["conv0p1s1"] == 4_000 and per_module["final"] == 66_048
    buffers = sum(b.numel() for name, b in full_model.named_buffers() if not name.endswith("num_batches_tracked"))
    assert buffers == 4_032


def test_initialisation_follows_minkowski_engine(full_model):
    sd = full_model.state_dict()
    # 3-D kernel: kaiming fan-out = out * kv; 2-D (1x1) kernel: ME's fan = size(0) = in channels.
    assert sd["block4.0.pwconv1.kernel"].std().item() == pytest.approx(math.sqrt(2 / (1024 * 27)), rel=0.02)
    assert sd["block4.0.conv.kernel"].std().item() == pytest.approx(math.sqrt(2 / 128), rel=0.02)
    # Transposed convs keep the uniform reset +-1/sqrt(out * kv): std = bound / sqrt(3).
    bound = 1 / math.sqrt(192 * 8)
    tr = sd["convtr4p16s2.kernel"]
    assert tr.abs().max().item() <= bound and tr.std().item() == pytest.approx(bound / math.sqrt(3), rel=0.02)
    assert sd["final.bias"].abs().max().item() <= 1 / math.sqrt(128)
    assert torch.all(sd["block3.0.norm1.weight"] == 1) and torch.all(sd["bn2.bn.weight"] == 1)
    assert sd["GeM_pool.p"].item() == 3.0
    compact_a = MinkUNeXt(MinkUNeXtConfig.compact(), seed=5).state_dict()
    compact_b = MinkUNeXt(MinkUNeXtConfig.compact(), seed=5).state_dict()
    compact_c = MinkUNeXt(MinkUNeXtConfig.compact(), seed=6).state_dict()
    assert all(torch.equal(compact_a[k], compact_b[k]) for k in compact_a)
    assert not torch.equal(compact_a["block2.0.pwconv1.kernel"], compact_c["block2.0.pwconv1.kernel"])


def test_forward_order_strides_and_concatenation_order():
    model = MinkUNeXt(MinkUNeXtConfig.compact(), seed=1).eval()
    calls, outputs = [], {}

    def record(name):
        def hook(module, args, out):
            calls.append(name)
            outputs.setdefault(name, out)

        return hook

    for name, module in model.named_children():
        module.register_forward_hook(record(name))
    block5_inputs = []
    model.block5.register_forward_pre_hook(lambda m, args: block5_inputs.append(args[0]))
    with torch.no_grad():
        model(sparse_input([tiny_voxels()]))
    expected = ["conv0p1s1", "bn0", "relu", "conv1p1s2", "bn1", "relu", "block1"]
    for level, (down, bn) in enumerate([("conv2p2s2", "bn2"), ("conv3p4s2", "bn3"), ("conv4p8s2", "bn4")], 2):
        expected += [down, bn, "relu", f"block{level}"]
    for k, up in [(4, "convtr4p16s2"), (5, "convtr5p8s2"), (6, "convtr6p4s2")]:
        expected += [up, f"bntr{k}", "relu", f"block{k + 1}"]
    expected += ["final", "GeM_pool"]
    assert calls == expected
    strides = {name: outputs[name].tensor_stride[0] for name in expected[:-1]}
    assert strides["conv0p1s1"] == 1 and strides["block1"] == 2 and strides["block4"] == 16
    assert strides["block5"] == 8 and strides["block7"] == 2 and strides["final"] == 2
    joined = block5_inputs[0].F
    up = torch.relu(outputs["bntr4"].F)
    assert torch.equal(joined[:, : up.shape[1]], up)  # [upsampled, skip]
    assert torch.equal(joined[:, up.shape[1] :], outputs["block3"].F)


@pytest.fixture(scope="module")
def authors_checkpoint(me_checkpoint):
    return load_checkpoint(me_checkpoint[0])


def test_authors_checkpoint_loads_strictly_and_matches_our_format(me_checkpoint, authors_checkpoint, tmp_path):
    state = me_checkpoint[1]
    authors = authors_checkpoint
    assert authors.header.authors_layout and authors.header.model == MinkUNeXtConfig()
    loaded = authors.model.state_dict()
    assert all(torch.equal(loaded[k], v) for k, v in state.items())
    ours_path = tmp_path / "ours.pt"
    save_checkpoint(ours_path, authors.model, PreprocessConfig(), sensors=["vlp16"], training_data="USyd weeks 1-52")
    ours = load_checkpoint(ours_path)
    assert ours.header.sensors == ["vlp16"] and ours.header.training_data == "USyd weeks 1-52"
    assert not ours.header.authors_layout and ours.header.preprocess == PreprocessConfig()
    x = [tiny_voxels(2, 300)]
    with torch.no_grad():
        out_authors = authors.model(sparse_input(x))
        out_ours = ours.model(sparse_input(x))
    assert out_authors.shape == (1, 512) and torch.isfinite(out_authors).all()
    assert torch.equal(out_authors, out_ours)


def test_prefixed_and_3d_1x1_kernels_load_without_surgery(tmp_path):
    model = MinkUNeXt(MinkUNeXtConfig.compact(), seed=3).eval()
    # DataParallel's "module." prefix, nesting under "model", and 1x1 kernels stored (1, in, out).
    wrapped = {f"module.{k}": (v[None] if k.endswith("0.conv.kernel") else v) for k, v in model.state_dict().items()}
    torch.save({"model": wrapped, "epoch": 400}, tmp_path / "wrapped.pth")
    loaded = load_checkpoint(tmp_path / "wrapped.pth")
    assert loaded.header.model.widths == model.config.widths
    x = [tiny_voxels(5, 400)]
    with torch.no_grad():
        assert torch.equal(loaded.model(sparse_input(x)), model(sparse_input(x)))


def test_wrong_checkpoints_raise_weights_errors_naming_file_and_keys(tmp_path):
    other = {"backbone.conv0.kernel": torch.zeros(125, 1, 64), "pooling.pooling.p": torch.ones(1)}
    torch.save(other, tmp_path / "minkloc3dv2.pth")
    with pytest.raises(WeightsError, match="minkloc3dv2.pth.*not a MinkUNeXt state_dict.*backbone.conv0.kernel"):
        load_checkpoint(tmp_path / "minkloc3dv2.pth")
    compact = MinkUNeXt(MinkUNeXtConfig.compact(), seed=0)
    edited = dict(compact.state_dict())
    edited["block5.0.pwconv1.kernel"] = torch.zeros(27, 48, 100)
    del edited["block7.0.norm.bias"]
    torch.save(edited, tmp_path / "edited.pth")
    with pytest.raises(WeightsError, match=r"edited.pth.*1 missing keys \['block7.0.norm.bias'\].*block5.0.pwconv1"):
        load_checkpoint(tmp_path / "edited.pth")
    save_checkpoint(tmp_path / "compact.pt", compact)
    payload = torch.load(tmp_path / "compact.pt", weights_only=True)
    payload["header"]["architecture"] = "pointnetvlad"
    torch.save(payload, tmp_path / "pnv.pt")
    with pytest.raises(WeightsError, match="pnv.pt.*architecture 'pointnetvlad'"):
        load_checkpoint(tmp_path / "pnv.pt")
    payload["header"]["architecture"] = "minkunext"
    payload["header"]["model_config"] = MinkUNeXtConfig(width=0.5).to_dict()  # header and weights disagree
    torch.save(payload, tmp_path / "lying.pt")
    with pytest.raises(WeightsError, match="lying.pt.*shape mismatches.*conv0p1s1.kernel: file \\(125, 1, 8\\)"):
        load_checkpoint(tmp_path / "lying.pt")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes((tmp_path / "compact.pt").read_bytes()[:5000])
    with pytest.raises(WeightsError, match="truncated.pt.*cannot read"):
        load_checkpoint(truncated)
    with pytest.raises(WeightsError, match="does not exist"):
        load_checkpoint(tmp_path / "absent.pt")


def dense_block(block, coords, feats, size):
    """The block on a dense grid: conv3d with the A.8.7 permutation, inactive sites zeroed after every op."""
    mask = torch.zeros(1, 1, size, size, size)
    mask[0, 0, coords[:, 0], coords[:, 1], coords[:, 2]] = 1
    x = torch.zeros(1, feats.shape[1], size, size, size)
    x[0, :, coords[:, 0], coords[:, 1], coords[:, 2]] = feats.T

    def conv1(t, kernel):
        return torch.einsum("bcxyz,co->boxyz", t, kernel) * mask

    def conv3(t, kernel):
        weight = kernel.view(3, 3, 3, kernel.shape[1], kernel.shape[2]).permute(4, 3, 2, 1, 0)
        return F.conv3d(t, weight, padding=1) * mask

    def ln(t, norm):
        moved = F.layer_norm(t.permute(0, 2, 3, 4, 1), (t.shape[1],), norm.weight, norm.bias, norm.eps)
        return moved.permute(0, 4, 1, 2, 3) * mask

    def gelu(t):
        return F.gelu(t) * mask

    out = gelu(ln(conv1(x, block.conv.kernel), block.norm))
    out = gelu(ln(conv3(out, block.pwconv1.kernel), block.norm1))
    out = ln(conv3(out, block.pwconv2.kernel), block.norm2)
    if block.downsample is None:
        shortcut = x
    else:
        bn = block.downsample[1].bn
        projected = conv1(x, block.downsample[0].kernel)
        shortcut = F.batch_norm(projected, bn.running_mean, bn.running_var, bn.weight, bn.bias, False, 0.0, bn.eps)
        shortcut = shortcut * mask
    out = gelu(out + shortcut)
    return out[0, :, coords[:, 0], coords[:, 1], coords[:, 2]].T


@pytest.mark.parametrize("block_name", ["block1", "block2"])
def test_block_matches_a_dense_recomputation(authors_checkpoint, block_name):
    model = authors_checkpoint.model
    block = getattr(model, block_name)[0]
    rng = np.random.default_rng(4)
    size = 9
    flat = rng.choice(size**3, size=200, replace=False)
    coords = np.stack(np.unravel_index(flat, (size,) * 3), 1)
    feats = torch.from_numpy(rng.normal(size=(200, block.conv.kernel.shape[0])).astype(np.float32))
    x = ME.SparseTensor(feats, ME.batched_coordinates([coords]))
    with torch.no_grad():
        sparse_out = block(x)
        dense_out = dense_block(block, torch.from_numpy(coords), feats, size)
    rows = {tuple(c): i for i, c in enumerate(sparse_out.C[:, 1:].tolist())}
    order = [rows[tuple(c)] for c in coords.tolist()]
    torch.testing.assert_close(sparse_out.F[order], dense_out, rtol=1e-4, atol=1e-5)


def test_compact_variants_scale_widths_and_cut_the_decoder():
    compact = MinkUNeXtConfig.compact()
    assert compact.widths == (8, (8, 16, 32, 64, 48, 48, 32, 32))
    short = MinkUNeXt(MinkUNeXtConfig(width=0.25, decoder_stages=2, keep_unused=False), seed=0).eval()
    names = {name for name, _ in short.named_children()}
    assert "block6" in names and "block7" not in names and "block8" not in names and short.pool_stride == 4
    assert short.final.kernel.shape == (48, 512)
    with torch.no_grad():
        out = short(sparse_input([tiny_voxels(0), tiny_voxels(1)]))
    assert out.shape == (2, 512) and torch.isfinite(out).all() and not torch.equal(out[0], out[1])
    with pytest.raises(ValueError):
        MinkUNeXtConfig(decoder_stages=4)


def randomize(model, seed):
    """Non-trivial values everywhere (BN running statistics and LN gains too), so no layer is an identity."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, tensor in list(model.named_parameters()) + list(model.named_buffers()):
            if name.endswith("num_batches_tracked"):
                continue
            if name.endswith("running_var"):
                tensor.copy_(torch.rand(tensor.shape, generator=g) + 0.5)
            elif name == "GeM_pool.p":
                tensor.fill_(2.5)
            elif name.endswith("weight") and tensor.dim() == 1:
                tensor.copy_(1 + 0.2 * torch.randn(tensor.shape, generator=g))
            else:
                fan = tensor.shape[-2] * (tensor.shape[0] if tensor.dim() == 3 else 1) if tensor.dim() > 1 else 10
                tensor.copy_(torch.randn(tensor.shape, generator=g) / math.sqrt(fan))
    return model


def dense_network(model, coords, feats, size):
    """The whole MinkUNeXt on dense grids per level (A.8): level l holds the sites of tensor stride 2^l at index
    c / 2^l; strided convs are stride-2 conv3d onto the floor-parents, transposed convs conv_transpose3d onto the
    encoder's sites; inactive sites are zeroed after every op."""
    masks = [torch.zeros(1, 1, size, size, size)]
    masks[0][0, 0, coords[:, 0], coords[:, 1], coords[:, 2]] = 1
    for _ in range(4):
        masks.append(F.max_pool3d(masks[-1], 2))
    x = torch.zeros(1, feats.shape[1], size, size, size)
    x[0, :, coords[:, 0], coords[:, 1], coords[:, 2]] = feats.T

    def submanifold(t, kernel, level):
        k = round(kernel.shape[0] ** (1 / 3))
        weight = kernel.view(k, k, k, kernel.shape[1], kernel.shape[2]).permute(4, 3, 2, 1, 0)
        return F.conv3d(t, weight, padding=k // 2) * masks[level]

    def down(t, conv, level):
        weight = conv.kernel.view(2, 2, 2, *conv.kernel.shape[1:]).permute(4, 3, 2, 1, 0)
        return F.conv3d(t, weight, stride=2) * masks[level + 1]

    def up(t, conv, level):
        weight = conv.kernel.view(2, 2, 2, *conv.kernel.shape[1:]).permute(3, 4, 2, 1, 0)
        return F.conv_transpose3d(t, weight, stride=2) * masks[level - 1]

    def bn_relu(t, module, level):
        bn = module.bn
        out = F.batch_norm(t, bn.running_mean, bn.running_var, bn.weight, bn.bias, False, 0.0, bn.eps)
        return torch.relu(out) * masks[level]

    def block(t, stage, level):
        b = stage[0]
        mask = masks[level]

        def conv1(u, kernel):
            return torch.einsum("bcxyz,co->boxyz", u, kernel) * mask

        def ln(u, norm):
            moved = F.layer_norm(u.permute(0, 2, 3, 4, 1), (u.shape[1],), norm.weight, norm.bias, norm.eps)
            return moved.permute(0, 4, 1, 2, 3) * mask

        out = F.gelu(ln(conv1(t, b.conv.kernel), b.norm)) * mask
        out = F.gelu(ln(submanifold(out, b.pwconv1.kernel, level), b.norm1)) * mask
        out = ln(submanifold(out, b.pwconv2.kernel, level), b.norm2)
        if b.downsample is None:
            shortcut = t
        else:
            bn = b.downsample[1].bn
            shortcut = F.batch_norm(
                conv1(t, b.downsample[0].kernel),
                bn.running_mean,
                bn.running_var,
                bn.weight,
                bn.bias,
                False,
                0.0,
                bn.eps,
            )
            shortcut = shortcut * mask
        return F.gelu(out + shortcut) * mask

    out = bn_relu(submanifold(x, model.conv0p1s1.kernel, 0), model.bn0, 0)
    out = bn_relu(down(out, model.conv1p1s2, 0), model.bn1, 1)
    b1 = block(out, model.block1, 1)
    b2 = block(bn_relu(down(b1, model.conv2p2s2, 1), model.bn2, 2), model.block2, 2)
    b3 = block(bn_relu(down(b2, model.conv3p4s2, 2), model.bn3, 3), model.block3, 3)
    out = block(bn_relu(down(b3, model.conv4p8s2, 3), model.bn4, 4), model.block4, 4)
    out = block(torch.cat([bn_relu(up(out, model.convtr4p16s2, 4), model.bntr4, 3), b3], 1), model.block5, 3)
    out = block(torch.cat([bn_relu(up(out, model.convtr5p8s2, 3), model.bntr5, 2), b2], 1), model.block6, 2)
    out = block(torch.cat([bn_relu(up(out, model.convtr6p4s2, 2), model.bntr6, 1), b1], 1), model.block7, 1)
    final = torch.einsum("bcxyz,co->boxyz", out, model.final.kernel) + model.final.bias.view(1, -1, 1, 1, 1)
    active = masks[1][0, 0].bool()
    values = final[0][:, active].T  # (voxels at stride 2, 512)
    p, eps = model.GeM_pool.p, model.GeM_pool.eps
    return values.clamp(min=eps).pow(p).mean(0, keepdim=True).pow(1 / p)


def test_whole_network_matches_a_dense_recomputation():
    model = randomize(MinkUNeXt(MinkUNeXtConfig.compact(), initialize=False), seed=9).eval()
    rng = np.random.default_rng(2)
    size = 16
    flat = rng.choice(size**3, size=250, replace=False)
    coords = np.stack(np.unravel_index(flat, (size,) * 3), 1)
    feats = torch.from_numpy(rng.random((250, 1)).astype(np.float32))
    with torch.no_grad():
        sparse_out = model(ME.SparseTensor(feats, ME.batched_coordinates([coords])))
        dense_out = dense_network(model, torch.from_numpy(coords), feats, size)
    assert sparse_out.abs().max() > 1e-3
    torch.testing.assert_close(sparse_out, dense_out, rtol=1e-4, atol=1e-6)

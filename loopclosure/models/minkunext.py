"""MinkUNeXt (Cabrera et al.), the network of MinkUNeXt-SI, on the pure-PyTorch sparse engine.

Module names, shapes and forward order follow the authors' ``model/minkunext.py`` exactly (spec A.2-A.7), so
a MinkowskiEngine-trained ``state_dict`` loads strictly: 171 keys and 43,477,473 parameters at full width,
including the modules the authors build but never run (``convtr7p2s2``, ``bntr7``, ``block8``).

A sparse U-Net: a k5 stem, four k2 s2 downsampling convs each followed by one ``MinkNeXtBlock`` (1x1 conv,
two 3x3x3 convs with 4x expansion, per-voxel LayerNorm, exact GELU, residual), three k2 s2 transposed convs
that write back onto the encoder's voxels and concatenate [upsampled, skip], a 1x1 conv to 512 channels and
GeM pooling over the stride-2 voxels. ``MinkUNeXtConfig.width`` scales every channel count and
``decoder_stages`` < 3 stops the decoder early (coarser pooling): compact variants that cannot load the
authors' weights.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
from torch import nn

from loopclosure import sparse as ME

AUTHORS_PLANES = (32, 64, 128, 256, 192, 192, 128, 128)


@dataclass(frozen=True)
class MinkUNeXtConfig:
    """MinkUNeXt architecture.

    Attributes:
        in_channels: input feature channels (1: equalised intensity for SI, ones for the other variants).
        out_channels: descriptor length (512).
        init_dim: stem width (32).
        planes: output channels of block1..block8 (the authors' (32, 64, 128, 256, 192, 192, 128, 128)).
        width: multiplier on ``init_dim`` and ``planes`` (1.0 is the authors' network).
        decoder_stages: 3 (the authors': pool at tensor stride 2), 2 (stride 4) or 1 (stride 8).
        keep_unused: build ``convtr7p2s2``, ``bntr7`` and ``block8`` as the authors do, so their
            checkpoints load strictly; they never run.
    """

    in_channels: int = 1
    out_channels: int = 512
    init_dim: int = 32
    planes: tuple[int, ...] = field(default=AUTHORS_PLANES)
    width: float = 1.0
    decoder_stages: int = 3
    keep_unused: bool = True

    @classmethod
    def compact(cls, **changes) -> MinkUNeXtConfig:
        """Quarter width (about 1/16 of the parameters and multiply-adds): CPU tests and fast benchmarks."""
        return cls(**{"width": 0.25, **changes})

    def scaled(self, channels: int) -> int:
        return max(1, int(round(channels * self.width)))

    @property
    def widths(self) -> tuple[int, tuple[int, ...]]:
        return self.scaled(self.init_dim), tuple(self.scaled(p) for p in self.planes)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> MinkUNeXtConfig:
        values = dict(values)
        values["planes"] = tuple(values.get("planes", AUTHORS_PLANES))
        return cls(**values)

    def __post_init__(self) -> None:
        if len(self.planes) != 8:
            raise ValueError(f"planes must list 8 block widths, got {len(self.planes)}")
        if self.decoder_stages not in (1, 2, 3):
            raise ValueError(f"decoder_stages must be 1, 2 or 3, got {self.decoder_stages}")


class MinkNeXtBlock(nn.Module):
    """Inverted bottleneck: 1x1 ``conv`` -> LN -> GELU -> 3x3x3 ``pwconv1`` (4x) -> LN -> GELU -> 3x3x3
    ``pwconv2`` -> LN, plus the (projected) input, then GELU. The ``pwconv`` names are the authors'."""

    expansion = 1

    def __init__(self, inplanes: int, planes: int, downsample: nn.Module | None = None):
        super().__init__()
        self.conv = ME.MinkowskiConvolution(inplanes, planes, kernel_size=1, stride=1, dimension=3)
        self.norm = ME.MinkowskiLayerNorm(planes)
        self.pwconv1 = ME.MinkowskiConvolution(planes, 4 * planes, kernel_size=3, stride=1, dimension=3)
        self.norm1 = ME.MinkowskiLayerNorm(4 * planes)
        self.pwconv2 = ME.MinkowskiConvolution(4 * planes, planes, kernel_size=3, stride=1, dimension=3)
        self.norm2 = ME.MinkowskiLayerNorm(planes)
        self.gelu = ME.MinkowskiGELU()
        self.downsample = downsample

    def forward(self, x: ME.SparseTensor) -> ME.SparseTensor:
        shortcut = x if self.downsample is None else self.downsample(x)
        out = self.gelu(self.norm(self.conv(x)))
        out = self.gelu(self.norm1(self.pwconv1(out)))
        out = self.norm2(self.pwconv2(out))
        return self.gelu(out + shortcut)


def make_stage(inplanes: int, planes: int) -> nn.Sequential:
    """One block per stage; a 1x1 conv + BN projection shortcut whenever the width changes (``_make_layer``)."""
    downsample = None
    if inplanes != planes:
        downsample = nn.Sequential(
            ME.MinkowskiConvolution(inplanes, planes, kernel_size=1, stride=1, dimension=3),
            ME.MinkowskiBatchNorm(planes),
        )
    return nn.Sequential(MinkNeXtBlock(inplanes, planes, downsample))


class MinkUNeXt(nn.Module):
    """The authors' MinkUNeXt; ``forward(SparseTensor) -> (B, out_channels)`` descriptors (not normalised).

    ``seed`` makes the authors' initialisation (``initialize_weights``) reproducible without touching torch's
    global generator; the authors' ``forward`` returns ``{"global": descriptor}``, this one the tensor.
    """

    def __init__(self, config: MinkUNeXtConfig | None = None, seed: int | None = None, initialize: bool = True):
        super().__init__()
        self.config = config = config or MinkUNeXtConfig()
        init_dim, planes = config.widths
        conv = ME.MinkowskiConvolution
        convtr = ME.MinkowskiConvolutionTranspose
        bn = ME.MinkowskiBatchNorm

        self.conv0p1s1 = conv(config.in_channels, init_dim, kernel_size=5, dimension=3)
        self.bn0 = bn(init_dim)
        self.conv1p1s2 = conv(init_dim, init_dim, kernel_size=2, stride=2, dimension=3)
        self.bn1 = bn(init_dim)
        self.block1 = make_stage(init_dim, planes[0])
        self.conv2p2s2 = conv(planes[0], planes[0], kernel_size=2, stride=2, dimension=3)
        self.bn2 = bn(planes[0])
        self.block2 = make_stage(planes[0], planes[1])
        self.conv3p4s2 = conv(planes[1], planes[1], kernel_size=2, stride=2, dimension=3)
        self.bn3 = bn(planes[1])
        self.block3 = make_stage(planes[1], planes[2])
        self.conv4p8s2 = conv(planes[2], planes[2], kernel_size=2, stride=2, dimension=3)
        self.bn4 = bn(planes[2])
        self.block4 = make_stage(planes[2], planes[3])

        # Decoder stage s upsamples the previous output and concatenates the skip of block (3 - s).
        skips = (planes[2], planes[1], planes[0])
        previous = planes[3]
        for stage in range(config.decoder_stages):
            k = 4 + stage
            setattr(
                self, f"convtr{k}p{2 ** (8 - k)}s2", convtr(previous, planes[k], kernel_size=2, stride=2, dimension=3)
            )
            setattr(self, f"bntr{k}", bn(planes[k]))
            setattr(self, f"block{k + 1}", make_stage(planes[k] + skips[stage], planes[k]))
            previous = planes[k]
        if config.keep_unused and config.decoder_stages == 3:
            self.convtr7p2s2 = convtr(planes[6], planes[7], kernel_size=2, stride=2, dimension=3)
            self.bntr7 = bn(planes[7])
            self.block8 = make_stage(planes[7] + init_dim, planes[7])

        self.final = conv(previous, config.out_channels, kernel_size=1, stride=1, bias=True, dimension=3)
        self.relu = ME.MinkowskiReLU()
        self.GeM_pool = ME.GeMPooling(p=3.0, eps=1e-6)
        if initialize:  # skipped when a checkpoint overwrites every weight anyway
            initialize_weights(self, seed)

    def forward(self, x: ME.SparseTensor) -> torch.Tensor:
        with ME.engine_threads():  # one scope for the whole pass: no OpenMP region between the layers
            return self._forward(x)

    def _forward(self, x: ME.SparseTensor) -> torch.Tensor:
        out = self.relu(self.bn0(self.conv0p1s1(x)))
        out = self.relu(self.bn1(self.conv1p1s2(out)))
        skips = []
        for level in range(1, 5):
            out = getattr(self, f"block{level}")(out)
            if level < 4:
                skips.append(out)
                down = getattr(self, f"conv{level + 1}p{2**level}s2")
                out = self.relu(getattr(self, f"bn{level + 1}")(down(out)))
        for stage in range(self.config.decoder_stages):
            k = 4 + stage
            out = self.relu(getattr(self, f"bntr{k}")(getattr(self, f"convtr{k}p{2 ** (8 - k)}s2")(out)))
            out = ME.cat(out, skips.pop())  # [upsampled, skip]: the loaded weights depend on this order
            out = getattr(self, f"block{k + 1}")(out)
        return self.GeM_pool(self.final(out))

    @property
    def pool_stride(self) -> int:
        return 2 ** (4 - self.config.decoder_stages)


def kernel_volume(kernel: torch.Tensor) -> int:
    return 1 if kernel.dim() == 2 else kernel.shape[0]


@torch.no_grad()
def initialize_weights(model: nn.Module, seed: int | None = None) -> None:
    """The authors' initialisation as it runs under MinkowskiEngine (spec A.5).

    Convolutions: kaiming-normal fan-out (std sqrt(2 / fan)), with ME's fan-out convention of out * kv for
    (kv, in, out) kernels but ``in`` for 2-D (in, out) kernels. Transposed convolutions are not
    ``MinkowskiConvolution`` subclasses in ME, so they keep the uniform +-1/sqrt(out * kv) reset. The only bias
    (``final``) keeps its uniform +-1/sqrt(in * kv). Norms: ones and zeros; GeM p = 3.
    """
    generator = torch.Generator().manual_seed(seed) if seed is not None else None
    for module in model.modules():
        if isinstance(module, ME.MinkowskiConvolutionTranspose):
            kernel = module.kernel
            bound = 1.0 / math.sqrt(kernel.shape[-1] * kernel_volume(kernel))
            _fill_uniform(kernel, bound, generator)
        elif isinstance(module, ME.MinkowskiConvolution):
            kernel = module.kernel
            fan = kernel.shape[0] if kernel.dim() == 2 else kernel.shape[0] * kernel.shape[2]
            _fill_normal(kernel, math.sqrt(2.0 / fan), generator)
            if getattr(module, "bias", None) is not None:
                _fill_uniform(module.bias, 1.0 / math.sqrt(kernel.shape[-2] * kernel_volume(kernel)), generator)
        elif isinstance(module, nn.BatchNorm1d):
            module.reset_parameters()
        elif isinstance(module, ME.MinkowskiLayerNorm):
            module.weight.fill_(1.0)
            module.bias.zero_()
        elif isinstance(module, ME.GeMPooling):
            module.p.fill_(3.0)


def _fill_uniform(tensor: torch.Tensor, bound: float, generator: torch.Generator | None) -> None:
    values = torch.empty(tensor.shape, dtype=torch.float32).uniform_(-bound, bound, generator=generator)
    tensor.copy_(values)


def _fill_normal(tensor: torch.Tensor, std: float, generator: torch.Generator | None) -> None:
    tensor.copy_(torch.empty(tensor.shape, dtype=torch.float32).normal_(0.0, std, generator=generator))

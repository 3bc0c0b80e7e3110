"""Sparse convolution engine in plain PyTorch with MinkowskiEngine's semantics and names.

``from loopclosure import sparse as ME`` then use ``ME.SparseTensor``, ``ME.MinkowskiConvolution`` ... as with
MinkowskiEngine: the weight layout (kernel (kv, in, out), first spatial axis fastest, 1x1 stride-1 kernels
(in, out), bias (1, out)) and the sparsity rules (submanifold stride 1, floor-parents for strided convs,
transposed convs onto the existing finer set) are ME's, so ME checkpoints load unchanged. Deterministic:
bit-identical run to run and for any thread count (``parallel`` says how the engine uses threads).
"""

from loopclosure.sparse.conv import (
    MinkowskiConvolution,
    MinkowskiConvolutionTranspose,
    SparseConvolutionFunction,
    convolve,
    gather_mm_scatter,
)
from loopclosure.sparse.coordinates import CoordinateKey, CoordinateManager, KernelMap, kernel_offsets
from loopclosure.sparse.dense import kernel_to_conv_transpose_weight, kernel_to_conv_weight
from loopclosure.sparse.modules import (
    GeMPooling,
    MinkowskiBatchNorm,
    MinkowskiGELU,
    MinkowskiGlobalAvgPooling,
    MinkowskiGlobalMaxPooling,
    MinkowskiGlobalSumPooling,
    MinkowskiLayerNorm,
    MinkowskiLinear,
    MinkowskiReLU,
    cat,
    global_pool,
)
from loopclosure.sparse.parallel import engine_threads
from loopclosure.sparse.quantization import batched_coordinates, sparse_quantize
from loopclosure.sparse.tensor import SparseTensor, from_dense, to_dense

__all__ = [
    "CoordinateKey",
    "CoordinateManager",
    "GeMPooling",
    "KernelMap",
    "MinkowskiBatchNorm",
    "MinkowskiConvolution",
    "MinkowskiConvolutionTranspose",
    "MinkowskiGELU",
    "MinkowskiGlobalAvgPooling",
    "MinkowskiGlobalMaxPooling",
    "MinkowskiGlobalSumPooling",
    "MinkowskiLayerNorm",
    "MinkowskiLinear",
    "MinkowskiReLU",
    "SparseConvolutionFunction",
    "SparseTensor",
    "batched_coordinates",
    "cat",
    "engine_threads",
    "from_dense",
    "convolve",
    "gather_mm_scatter",
    "global_pool",
    "kernel_offsets",
    "kernel_to_conv_transpose_weight",
    "kernel_to_conv_weight",
    "sparse_quantize",
    "to_dense",
]

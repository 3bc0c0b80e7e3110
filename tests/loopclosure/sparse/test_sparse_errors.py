"""Bad input raises the library's errors with a message that says what is wrong."""

import pytest
import torch

from loopclosure import sparse as ME
from odometry.base.errors import ConfigError, DataError


def test_non_integer_coordinates():
    with pytest.raises(DataError, match="integer"):
        ME.SparseTensor(torch.ones(2, 1), torch.tensor([[0, 0.5, 0, 0], [0, 1, 0, 0]]))


def test_negative_batch_index():
    with pytest.raises(DataError, match="batch"):
        ME.SparseTensor(torch.ones(2, 1), torch.tensor([[0, 0, 0, 0], [-1, 1, 0, 0]], dtype=torch.int32))


def test_feature_row_count_mismatch():
    with pytest.raises(DataError, match="3 rows but coordinates have 2"):
        ME.SparseTensor(torch.ones(3, 1), torch.tensor([[0, 0, 0, 0], [0, 1, 0, 0]], dtype=torch.int32))


def test_duplicate_and_misaligned_coordinates():
    with pytest.raises(DataError, match="duplicate"):
        ME.SparseTensor(torch.ones(2, 1), torch.tensor([[0, 1, 0, 0], [0, 1, 0, 0]], dtype=torch.int32))
    with pytest.raises(DataError, match="multiples of the tensor stride"):
        ME.SparseTensor(torch.ones(1, 1), torch.tensor([[0, 1, 0, 0]], dtype=torch.int32), tensor_stride=2)
    other = ME.SparseTensor(torch.ones(1, 1), torch.tensor([[0, 1, 0, 0]], dtype=torch.int32))
    with pytest.raises(DataError, match="2 spatial axes, the manager 3"):
        ME.SparseTensor(
            torch.ones(1, 1), torch.tensor([[0, 1, 0]], dtype=torch.int32), coordinate_manager=other.coordinate_manager
        )


def test_cat_of_different_coordinate_sets():
    a = ME.SparseTensor(torch.ones(1, 1), torch.tensor([[0, 0, 0, 0]], dtype=torch.int32))
    b = ME.SparseTensor(torch.ones(1, 1), torch.tensor([[0, 0, 0, 0]], dtype=torch.int32))
    with pytest.raises(DataError, match="coordinate set"):
        ME.cat(a, b)
    down = ME.MinkowskiConvolution(1, 1, kernel_size=2, stride=2)(a)
    with pytest.raises(DataError, match="coordinate set"):
        ME.cat(a, down)
    with pytest.raises(DataError, match="different coordinate sets"):
        _ = a + down


def test_wrong_channels_and_bad_configuration():
    x = ME.SparseTensor(torch.ones(1, 2), torch.tensor([[0, 0, 0, 0]], dtype=torch.int32))
    with pytest.raises(DataError, match="expects 3 input channels"):
        ME.MinkowskiConvolution(3, 1, kernel_size=3)(x)
    with pytest.raises(ConfigError, match="kernel_size"):
        ME.MinkowskiConvolution(2, 1, kernel_size=0)
    with pytest.raises(ConfigError, match="does not divide"):
        ME.MinkowskiConvolutionTranspose(2, 1, kernel_size=2, stride=2)(x)
    coarse = ME.SparseTensor(torch.ones(1, 2), torch.tensor([[0, 2, 0, 0]], dtype=torch.int32), tensor_stride=2)
    with pytest.raises(ConfigError, match="no coordinate set at tensor stride"):
        ME.MinkowskiConvolutionTranspose(2, 1, kernel_size=2, stride=2)(coarse)
    with pytest.raises(ConfigError, match="mode"):
        ME.sparse_quantize(torch.zeros(2, 3), mode="median")
    with pytest.raises(ConfigError, match="pooling mode"):
        ME.global_pool(x, "median")

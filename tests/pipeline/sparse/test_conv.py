"""Sparse convolutions against dense conv3d / conv_transpose3d on the densified grid (float64)."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest
import torch
import torch.nn.functional as F

from pipeline.sparse import (
    CoordinateManager,
    KernelMap,
    SparseConv3d,
    SparseConvTranspose3d,
    SparseTensor,
    kernel_offsets,
    neighbour_rows,
    restrict_kernel_map,
    sparse_conv,
)
from pipeline.sparse.conv import _add_rows
from pipeline.sparse.kernel_map import _build_by_columns, build_kernel_map
from pipeline.sparse.keys import offset_keys, pack_keys


@pytest.fixture
def restore_threads() -> Iterator[None]:
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def random_coords(seed: int, extent: int = 9, density: float = 0.3, low: int = -5, batches: int = 2) -> torch.Tensor:
    """(M, 4) unique int64 voxels: each cell of [low, low + extent)^3 occupied with probability ``density``."""
    gen = torch.Generator().manual_seed(seed)
    axis = torch.arange(low, low + extent)
    grid = torch.cartesian_prod(torch.arange(batches), axis, axis, axis)
    keep = torch.rand(len(grid), generator=gen) < density
    return grid[keep]


def densify(coords: torch.Tensor, features: torch.Tensor, origin: int, stride: int, size: int) -> torch.Tensor:
    """(B, C, size, size, size) dense grid of stride-``stride`` cells starting at ``origin`` (differentiable)."""
    index = (coords[:, 1:] - origin) // stride
    batches = int(coords[:, 0].max()) + 1
    dense = features.new_zeros(batches, size, size, size, features.shape[1])
    dense = dense.index_put((coords[:, 0], index[:, 0], index[:, 1], index[:, 2]), features)
    return dense.permute(0, 4, 1, 2, 3)


def read_sites(dense: torch.Tensor, coords: torch.Tensor, origin: int, stride: int, shift: int = 0) -> torch.Tensor:
    """(M, C) values of a dense (B, C, X, Y, Z) grid at the voxels ``coords`` (index shifted by ``shift``)."""
    index = (coords[:, 1:] - origin) // stride + shift
    return dense.permute(0, 2, 3, 4, 1)[coords[:, 0], index[:, 0], index[:, 1], index[:, 2]]


def sparse_weight(dense_weight: torch.Tensor) -> torch.Tensor:
    """conv3d weight (C_out, C_in, k, k, k) -> sparse layout (k^3, C_in, C_out)."""
    c_out, c_in = dense_weight.shape[:2]
    return dense_weight.permute(2, 3, 4, 1, 0).reshape(-1, c_in, c_out)


def sparse_weight_transposed(dense_weight: torch.Tensor) -> torch.Tensor:
    """conv_transpose3d weight (C_in, C_out, k, k, k) -> sparse layout (k^3, C_in, C_out)."""
    c_in, c_out = dense_weight.shape[:2]
    return dense_weight.permute(2, 3, 4, 0, 1).reshape(-1, c_in, c_out)


def assert_same_values_and_grads(
    sparse_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    dense_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    features: torch.Tensor,
    weight: torch.Tensor,
) -> None:
    """Both functions of (features, weight) agree in value and in the gradients of a random linear loss."""
    features = features.requires_grad_()
    weight = weight.requires_grad_()
    out_sparse, out_dense = sparse_fn(features, weight), dense_fn(features, weight)
    torch.testing.assert_close(out_sparse, out_dense, rtol=1e-10, atol=1e-10)
    upstream = torch.randn(out_dense.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    grads_sparse = torch.autograd.grad((out_sparse * upstream).sum(), [features, weight])
    grads_dense = torch.autograd.grad((out_dense * upstream).sum(), [features, weight])
    for grad_sparse, grad_dense in zip(grads_sparse, grads_dense, strict=True):
        torch.testing.assert_close(grad_sparse, grad_dense, rtol=1e-10, atol=1e-10)


def random_inputs(num_rows: int, c_in: int, c_out: int, kernel_size: int, seed: int) -> tuple[torch.Tensor, ...]:
    gen = torch.Generator().manual_seed(seed)
    features = torch.randn(num_rows, c_in, dtype=torch.float64, generator=gen)
    weight = torch.randn(c_out, c_in, kernel_size, kernel_size, kernel_size, dtype=torch.float64, generator=gen)
    return features, weight


# (kernel size, C_in): C_in * k^3 <= 256 takes the dense-gather path, larger the gather-GEMM-scatter path
@pytest.mark.parametrize(("kernel_size", "c_in"), [(3, 3), (3, 16), (5, 1), (5, 4)])
def test_submanifold_conv_matches_dense_conv3d(kernel_size: int, c_in: int) -> None:
    coords = random_coords(seed=kernel_size * 100 + c_in)
    kernel_map = CoordinateManager(coords).kernel_map(1, 1, kernel_size)
    features, dense_weight = random_inputs(len(coords), c_in, 5, kernel_size, seed=c_in)
    origin, size = -5, 9

    def dense_fn(f: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        out = F.conv3d(densify(coords, f, origin, 1, size), w, padding=(kernel_size - 1) // 2)
        return read_sites(out, coords, origin, 1)

    assert_same_values_and_grads(
        lambda f, w: sparse_conv(f, sparse_weight(w), kernel_map), dense_fn, features, dense_weight
    )


# (kernel size, input tensor stride, C_in); output stride = 2 x input stride, dense grid origin a multiple of it
@pytest.mark.parametrize(
    ("kernel_size", "stride_in", "c_in"), [(3, 1, 3), (3, 1, 16), (2, 1, 3), (2, 1, 40), (3, 2, 16)]
)
def test_strided_conv_matches_dense_conv3d(kernel_size: int, stride_in: int, c_in: int) -> None:
    manager = CoordinateManager(random_coords(seed=kernel_size + stride_in, extent=12, low=-6))
    stride_out = 2 * stride_in
    coords_in, coords_out = manager.coords(stride_in), manager.coords(stride_out)
    kernel_map = manager.kernel_map(stride_in, stride_out, kernel_size)
    features, dense_weight = random_inputs(len(coords_in), c_in, 6, kernel_size, seed=kernel_size)
    origin, size = -8, 16 // stride_in  # [-8, 8) in finest units
    padding = (kernel_size - 1) // 2

    def dense_fn(f: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        out = F.conv3d(densify(coords_in, f, origin, stride_in, size), w, stride=2, padding=padding)
        return read_sites(out, coords_out, origin, stride_out)

    assert len(coords_out) < len(coords_in)
    assert_same_values_and_grads(
        lambda f, w: sparse_conv(f, sparse_weight(w), kernel_map), dense_fn, features, dense_weight
    )


@pytest.mark.parametrize(("kernel_size", "stride_fine", "c_in"), [(3, 1, 4), (3, 1, 24), (2, 1, 24), (3, 2, 24)])
def test_transposed_conv_matches_dense_conv_transpose3d(kernel_size: int, stride_fine: int, c_in: int) -> None:
    manager = CoordinateManager(random_coords(seed=kernel_size * stride_fine, extent=12, low=-6))
    stride_coarse = 2 * stride_fine
    coords_fine, coords_coarse = manager.coords(stride_fine), manager.coords(stride_coarse)
    kernel_map = manager.kernel_map(stride_fine, stride_coarse, kernel_size).transposed
    features, weight_co_ci = random_inputs(len(coords_coarse), c_in, 5, kernel_size, seed=3)
    dense_weight = weight_co_ci.transpose(0, 1).contiguous()  # (C_in, C_out, k, k, k)
    origin, size = -8, 16 // stride_coarse
    padding = (kernel_size - 1) // 2

    def dense_fn(f: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        # unpadded transposed conv: fine cell i of the padded output is cell i + padding here
        out = F.conv_transpose3d(densify(coords_coarse, f, origin, stride_coarse, size), w, stride=2)
        return read_sites(out, coords_fine, origin, stride_fine, shift=padding)

    assert_same_values_and_grads(
        lambda f, w: sparse_conv(f, sparse_weight_transposed(w), kernel_map), dense_fn, features, dense_weight
    )


def small_maps() -> dict[str, tuple[KernelMap, int]]:
    """Small kernel maps and their input widths, one per code path."""
    manager = CoordinateManager(random_coords(seed=7, extent=5, density=0.4, batches=1))
    return {
        "submanifold k3 scatter": (manager.kernel_map(1, 1, 3), 10),
        "submanifold k5 dense gather": (manager.kernel_map(1, 1, 5), 1),
        "strided k3": (manager.kernel_map(1, 2, 3), 10),
        "transposed k3": (manager.kernel_map(1, 2, 3).transposed, 10),
        "strided k2 dense gather": (manager.kernel_map(1, 2, 2), 2),
    }


@pytest.mark.parametrize("name", list(small_maps()))
def test_gradcheck(name: str) -> None:
    kernel_map, c_in = small_maps()[name]
    gen = torch.Generator().manual_seed(0)
    features = torch.randn(kernel_map.num_in, c_in, dtype=torch.float64, generator=gen, requires_grad=True)
    weight = torch.randn(kernel_map.kernel_volume, c_in, 3, dtype=torch.float64, generator=gen, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f, w: sparse_conv(f, w, kernel_map), (features, weight))


def test_one_and_two_threads_agree(restore_threads: None) -> None:
    coords = random_coords(seed=11, extent=24, density=0.25)
    x = SparseTensor.from_coords(coords, torch.randn(len(coords), 32, dtype=torch.float64))
    down = SparseConv3d(32, 32, kernel_size=3, stride=2).double()
    layers = [SparseConv3d(32, 32, kernel_size=3).double(), down, SparseConvTranspose3d(32, 32, 3, stride=2).double()]

    def run(threads: int) -> list[torch.Tensor]:
        torch.set_num_threads(threads)
        features = x.features.clone().requires_grad_()
        y = SparseTensor(features, 1, x.manager)
        for layer in layers:
            y = layer(y)
        params = [layer.weight for layer in layers]
        grads = torch.autograd.grad(y.features.square().sum(), [features, *params])
        return [y.features.detach(), *grads]

    for one, two in zip(run(1), run(2), strict=True):
        torch.testing.assert_close(one, two, rtol=1e-12, atol=1e-12)


def test_kernel_map_pairs_follow_the_offset_definition() -> None:
    manager = CoordinateManager(random_coords(seed=5, extent=10))
    coords_in, coords_out = manager.coords(2), manager.coords(4)
    kernel_map = manager.kernel_map(2, 4, 3)
    offsets = kernel_offsets(3)
    offset_of_pair = torch.repeat_interleave(torch.arange(27), torch.tensor(kernel_map.offset_counts))
    expected = coords_out[kernel_map.out_index, 1:] + 2 * offsets[offset_of_pair]
    assert torch.equal(coords_in[kernel_map.in_index, 1:], expected)
    assert torch.equal(coords_in[kernel_map.in_index, 0], coords_out[kernel_map.out_index, 0])
    # every input voxel within the kernel of an output voxel is found: brute force over all pairs
    diff = (coords_in[:, None, 1:] - coords_out[None, :, 1:]) // 2
    exact = (coords_in[:, None, 1:] - coords_out[None, :, 1:]) % 2 == 0
    same_batch = coords_in[:, None, 0] == coords_out[None, :, 0]
    within = (exact & (diff >= -1) & (diff <= 1)).all(dim=2) & same_batch
    assert int(within.sum()) == len(kernel_map.in_index)


def test_kernel_maps_are_cached_and_shared() -> None:
    manager = CoordinateManager(random_coords(seed=2))
    assert manager.kernel_map(1, 2, 3) is manager.kernel_map(1, 2, 3)
    x = SparseTensor.from_coords(random_coords(seed=2), torch.ones(len(random_coords(seed=2)), 1))
    down = SparseConv3d(1, 4, kernel_size=3, stride=2)(x)
    up = SparseConvTranspose3d(4, 2, kernel_size=3, stride=2)(down)
    assert up.stride == 1 and torch.equal(up.coords, x.coords)
    assert set(x.manager._kernel_maps) == {(1, 2, 3)}


def test_layers_reject_bad_arguments() -> None:
    with pytest.raises(ValueError, match="odd kernel_size"):
        SparseConv3d(4, 4, kernel_size=2)
    with pytest.raises(ValueError, match="stride >= 2"):
        SparseConvTranspose3d(4, 4, kernel_size=3, stride=1)
    kernel_map = CoordinateManager(random_coords(seed=1)).kernel_map(1, 1, 3)
    with pytest.raises(ValueError, match="weight must have shape"):
        sparse_conv(torch.zeros(kernel_map.num_in, 4), torch.zeros(9, 4, 4), kernel_map)
    with pytest.raises(ValueError, match="features_in must have shape"):
        sparse_conv(torch.zeros(3, 4), torch.zeros(27, 4, 4), kernel_map)


@pytest.mark.parametrize(("kernel_size", "channels_in"), [(3, 6), (3, 40), (5, 3)])
def test_a_map_restricted_to_some_output_rows_gives_those_rows_of_the_full_conv(kernel_size, channels_in):
    coords = random_coords(7, extent=11)
    manager = CoordinateManager(coords)
    full_map = manager.kernel_map(1, 1, kernel_size)
    gen = torch.Generator().manual_seed(1)
    features = torch.randn(len(coords), channels_in, generator=gen, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(kernel_size**3, channels_in, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    out_rows = torch.sort(torch.randperm(len(coords), generator=gen)[: len(coords) // 5]).values
    in_rows = neighbour_rows(full_map, out_rows)
    restricted = restrict_kernel_map(full_map, out_rows, in_rows)
    full = sparse_conv(features, weight, full_map)[out_rows]
    part = sparse_conv(features[in_rows], weight, restricted)
    torch.testing.assert_close(part, full, rtol=1e-12, atol=1e-12)
    # and the gradients of a loss on those rows
    upstream = torch.randn(part.shape, generator=gen, dtype=torch.float64)
    grads_full = torch.autograd.grad((full * upstream).sum(), (features, weight))
    grads_part = torch.autograd.grad((part * upstream).sum(), (features, weight))
    for got, expected in zip(grads_part, grads_full, strict=True):
        torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-12)


def test_a_restricted_map_refuses_input_rows_that_miss_a_neighbour():
    coords = random_coords(3, extent=7, density=0.6)
    full_map = CoordinateManager(coords).kernel_map(1, 1, 3)
    out_rows = torch.arange(10)
    with pytest.raises(ValueError, match="every input neighbour"):
        restrict_kernel_map(full_map, out_rows, out_rows)


def built_maps() -> dict[str, KernelMap]:
    """One map of every kind the project builds, on a cloud large enough for several chunks at 24 channels."""
    manager = CoordinateManager(random_coords(seed=13, extent=40, density=0.3))
    full = manager.kernel_map(1, 1, 3)
    out_rows = torch.arange(0, full.num_out, 3)
    return {
        "submanifold k3": full,
        "strided k3": manager.kernel_map(1, 2, 3),
        "strided k2": manager.kernel_map(1, 2, 2),
        "transposed k3": manager.kernel_map(1, 2, 3).transposed,
        "restricted k3": restrict_kernel_map(full, out_rows, neighbour_rows(full, out_rows)),
    }


@pytest.mark.parametrize("name", list(built_maps()))
def test_no_row_occurs_twice_within_an_offset(name: str) -> None:
    """What the CPU scatter relies on to add an offset's rows in parallel."""
    kernel_map = built_maps()[name]
    for _, start, stop in kernel_map.offset_slices():
        for index in (kernel_map.in_index[start:stop], kernel_map.out_index[start:stop]):
            assert len(torch.unique(index)) == stop - start


@pytest.mark.parametrize("name", ["submanifold k3", "transposed k3"])
def test_the_cpu_scatter_adds_exactly_what_index_add_adds(name: str, restore_threads: None) -> None:
    kernel_map = built_maps()[name]
    chunks = kernel_map.pair_chunks((1 << 20) // 24)
    assert len(chunks) > 1  # chunks that cut an offset, and offsets that share a chunk
    gen = torch.Generator().manual_seed(3)
    for threads in (1, 2):
        torch.set_num_threads(threads)
        for index in (kernel_map.out_index, kernel_map.in_index):
            start_values = torch.randn(int(index.max()) + 1, 24, generator=gen)
            ours, reference = start_values.clone(), start_values.clone()
            for start, stop, pieces in chunks:
                rows = torch.randn(stop - start, 24, generator=gen)
                _add_rows(ours, index[start:stop], rows, pieces)
                reference.index_add_(0, index[start:stop], rows)
            assert torch.equal(ours, reference)


def map_inputs(manager: CoordinateManager, stride_in: int, stride_out: int) -> tuple[torch.Tensor, ...]:
    """build_kernel_map's key inputs as the manager makes them: (sorted input keys, their rows, output keys, the
    output rows by ascending key)."""
    sorted_keys_in, order_in = manager.sorted_keys(stride_in)
    coords_out = manager.coords(stride_out)
    base_keys_out = pack_keys(coords_out[:, 0], torch.div(coords_out[:, 1:], stride_in, rounding_mode="floor"))
    return sorted_keys_in, order_in, base_keys_out, manager.sorted_keys(stride_out)[1]


@pytest.mark.parametrize(
    ("stride_in", "stride_out", "kernel_size"),
    [(1, 2, 1), (1, 1, 3), (1, 1, 5), (2, 2, 3), (1, 2, 2), (1, 2, 3), (2, 4, 3)],
)
def test_the_cpu_kernel_map_is_the_torch_one(
    stride_in: int, stride_out: int, kernel_size: int, restore_threads: None
) -> None:
    """The numba walk against torch's per-column search, pair for pair, in voxels stored in a shuffled order, with
    the outputs walked by ascending key, in row order and backwards (a binary search wherever the walk would move
    back), at one and two threads."""
    coords = random_coords(seed=17, extent=30, density=0.3)
    coords = coords[torch.randperm(len(coords), generator=torch.Generator().manual_seed(0))]
    sorted_keys_in, order_in, base_keys_out, by_key = map_inputs(CoordinateManager(coords), stride_in, stride_out)
    low = -((kernel_size - 1) // 2)
    identity = -low * (kernel_size**2 + kernel_size + 1) if stride_in == stride_out else None
    column_keys = offset_keys(kernel_offsets(kernel_size)[::kernel_size])
    reference = _build_by_columns(sorted_keys_in, order_in, base_keys_out, kernel_size, column_keys, identity)
    assert len(reference.in_index) > 0  # a map with neighbours to find
    for threads in (1, 2):
        torch.set_num_threads(threads)
        for order_out in (by_key, None, by_key.flip(0)):
            ours = build_kernel_map(
                sorted_keys_in, order_in, base_keys_out, kernel_size, stride_in == stride_out, order_out
            )
            assert torch.equal(ours.in_index, reference.in_index)
            assert torch.equal(ours.out_index, reference.out_index)
            assert ours.offset_counts == reference.offset_counts and ours.identity_offset == reference.identity_offset


def test_a_cpu_kernel_map_without_inputs_or_outputs_is_empty() -> None:
    keys = torch.tensor([3, 7, 8], dtype=torch.int64)
    empty = torch.zeros(0, dtype=torch.int64)
    no_inputs = build_kernel_map(empty, empty, keys, 3, False, torch.arange(3))
    no_outputs = build_kernel_map(keys, torch.arange(3), empty, 3, False, empty)
    for kernel_map in (no_inputs, no_outputs):
        assert len(kernel_map.in_index) == len(kernel_map.out_index) == 0 and kernel_map.offset_counts == (0,) * 27

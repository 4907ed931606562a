"""Feature top-k: the CPU kernels (by row and by column) against torch.topk / a stable sort, the torch path they
replace, and both directions from one pass against two searches."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from pipeline.labeler import knn
from pipeline.labeler.knn import feature_topk, feature_topk_both
from pipeline.labeler.knn_cpu import COLUMN_PART, GROUP, RunningTop, RunningTopColumns


def top_rows_cpu(block: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The row kernel on one block holding every key of its rows."""
    top = RunningTop(len(block), k, block.shape[1])
    top.merge(block, 0)
    return top.result()


def top_columns_cpu(block: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The column kernel on the transposed block (the rows' keys as rows), in two blocks of keys."""
    keys = block.T.contiguous()
    top = RunningTopColumns(len(block), k)
    half = len(keys) // 2
    top.merge(keys[:half], 0)
    top.merge(keys[half:], half)
    return top.result()


KERNELS = {"by row": top_rows_cpu, "by column": top_columns_cpu}


def stable_top(block: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Reference: descending values, ties by ascending index (a stable sort of the negated values)."""
    order = np.argsort(-block, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(block, order, axis=1), order


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("width", [5, GROUP - 1, GROUP, 3 * GROUP + 7, 1000])
@pytest.mark.parametrize("k", [1, 2, 5])
def test_the_kernels_give_the_top_k_of_every_row_in_order(kernel: str, width: int, k: int) -> None:
    """The column kernel's queries are the rows here: two full parts of COLUMN_PART and a shorter one; its keys
    come in two blocks of width / 2, so tiles are full and short."""
    generator = torch.Generator().manual_seed(width * 10 + k)
    rows = 2 * COLUMN_PART + 44 if kernel == "by column" else 37
    block = torch.randn(rows, width, generator=generator)
    values, indices = KERNELS[kernel](block, k)
    expected_values, expected_indices = stable_top(block.numpy(), k)
    np.testing.assert_array_equal(indices.numpy(), expected_indices)
    np.testing.assert_array_equal(values.numpy(), expected_values)
    reference = torch.topk(block, k, dim=1)  # distinct values: torch's order is the same
    assert torch.equal(indices, reference.indices) and torch.equal(values, reference.values)


@pytest.mark.parametrize("kernel", KERNELS)
def test_ties_keep_the_first_index_and_infinities_are_ranked(kernel: str) -> None:
    rows = np.array(
        [
            [0.5, 0.5, 0.1, 0.5, 0.9] + [0.0] * 30,  # equal maxima across groups and within one
            [-np.inf] * 35,  # nothing finite: the first k, in order
            [1.0] + [-np.inf] * 33 + [2.0],
            [0.0] * 17 + [3.0] + [0.0] * 17,
        ],
        dtype=np.float32,
    )
    if kernel == "by column":  # whole parts of queries, screened by their vectorised path (k 12: lists still short)
        rows = np.tile(rows, (COLUMN_PART // 2, 1))
    for k in (1, 3, 4, 12):
        values, indices = KERNELS[kernel](torch.from_numpy(rows), k)
        expected_values, expected_indices = stable_top(rows, k)
        np.testing.assert_array_equal(indices.numpy(), expected_indices)
        np.testing.assert_array_equal(values.numpy(), expected_values)


def test_the_kernel_path_of_feature_topk_equals_the_torch_path() -> None:
    """Unit features as DCRM's: the same neighbours and similarities as matmul + torch.topk / torch.max (the
    previous implementation, still the path for other devices and dtypes), at one and two threads."""
    generator = torch.Generator().manual_seed(3)
    queries = F.normalize(torch.randn(700, 32, generator=generator), dim=1)
    keys = F.normalize(torch.randn(2100, 32, generator=generator), dim=1)
    threads = torch.get_num_threads()
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            for k in (1, 5):
                values, indices = feature_topk(queries, keys, k, chunk=256)
                block = queries @ keys.T
                top = torch.max(block, dim=1, keepdim=True) if k == 1 else torch.topk(block, k, dim=1)
                assert torch.equal(indices, top.indices)
                torch.testing.assert_close(values, top.values, rtol=0, atol=1e-6)  # one matmul vs chunks
                as_double = feature_topk(queries.double(), keys.double(), k)  # the torch path
                assert torch.equal(as_double[1], indices)
            assert torch.get_num_threads() == n
    finally:
        torch.set_num_threads(threads)
    with pytest.raises(ValueError, match="top-5 needs at least 5 keys"):
        feature_topk(queries, keys[:4], 5)
    empty_values, empty_indices = feature_topk(queries[:0], keys, 5)
    assert empty_values.shape == (0, 5) and empty_indices.shape == (0, 5)


@pytest.mark.parametrize("block", [37, GROUP, 100])
def test_keys_in_several_blocks_give_the_top_k_over_all_of_them(block: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """Small integer features: every similarity is exact whatever the matmul's order, and ties are many, also
    across blocks; the first key of equal similarities stays first."""
    monkeypatch.setattr(knn, "KEY_BLOCK", block)
    generator = torch.Generator().manual_seed(block)
    queries = torch.randint(-3, 4, (300, 8), generator=generator).float()
    keys = torch.randint(-3, 4, (1000, 8), generator=generator).float()
    for k in (1, 5):
        values, indices = feature_topk(queries, keys, k, chunk=128)
        expected_values, expected_indices = stable_top((queries.double() @ keys.double().T).numpy(), k)
        np.testing.assert_array_equal(indices.numpy(), expected_indices)
        np.testing.assert_array_equal(values.numpy(), expected_values)


def test_both_directions_from_one_pass_equal_two_searches(monkeypatch: pytest.MonkeyPatch) -> None:
    """Unit features as DCRM's: the neighbours and the similarities themselves (the matmul's dot products are
    symmetric here) of two feature_topk calls, for query sets that take the one pass (every row, most rows) and
    one that does not, in keys of several blocks, at one and two threads."""
    monkeypatch.setattr(knn, "KEY_BLOCK", 700)
    generator = torch.Generator().manual_seed(2)
    a = F.normalize(torch.randn(1500, 32, generator=generator), dim=1)
    b = F.normalize(torch.randn(1800, 32, generator=generator), dim=1)
    most_a = torch.sort(torch.randperm(1500, generator=generator)[:1200]).values
    most_b = torch.randperm(1800, generator=generator)[:1400]  # not ascending, as a caller may pass them
    few_b = torch.randperm(1800, generator=generator)[:100]
    threads = torch.get_num_threads()
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            for rows_a, rows_b in ((None, None), (most_a, most_b), (most_a[:100], few_b)):
                (values_ab, indices_ab), (values_ba, indices_ba) = feature_topk_both(a, b, 5, rows_a, rows_b, chunk=256)
                expected_ab = feature_topk(a if rows_a is None else a[rows_a], b, 5, chunk=256)
                expected_ba = feature_topk(b if rows_b is None else b[rows_b], a, 5, chunk=256)
                for got, expected in ((values_ab, expected_ab[0]), (indices_ab, expected_ab[1]),
                                      (values_ba, expected_ba[0]), (indices_ba, expected_ba[1])):  # fmt: skip
                    assert torch.equal(got, expected)
    finally:
        torch.set_num_threads(threads)


def test_both_directions_keep_the_first_of_tied_keys_and_fall_back_on_non_finite_features(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Small integer features (exact similarities, many ties, also across blocks of rows and of keys): both
    directions against a stable sort in float64. A NaN feature takes the two separate searches."""
    monkeypatch.setattr(knn, "KEY_BLOCK", 100)
    generator = torch.Generator().manual_seed(5)
    a = torch.randint(-3, 4, (500, 8), generator=generator).float()
    b = torch.randint(-3, 4, (450, 8), generator=generator).float()
    similarity = (a.double() @ b.double().T).numpy()
    for k in (1, 5):
        a_to_b, b_to_a = feature_topk_both(a, b, k, chunk=64)
        for (values, indices), block in ((a_to_b, similarity), (b_to_a, similarity.T)):
            expected_values, expected_indices = stable_top(block, k)
            np.testing.assert_array_equal(indices.numpy(), expected_indices)
            np.testing.assert_array_equal(values.numpy(), expected_values)
    a[3, 0] = float("nan")
    both = feature_topk_both(a, b, 5, chunk=64)
    separate = (feature_topk(a, b, 5, chunk=64), feature_topk(b, a, 5, chunk=64))
    for got, expected in zip(both, separate, strict=True):
        assert torch.equal(got[1], expected[1])

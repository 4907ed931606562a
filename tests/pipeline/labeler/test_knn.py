"""Feature top-k: the CPU kernels against torch.topk / a stable sort and the torch path they replace, in one block
and in several, and both directions of feature_topk_both, from one pass and from two searches."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from pipeline.labeler import knn
from pipeline.labeler.knn import feature_topk, feature_topk_both
from pipeline.labeler.knn_cpu import GROUP, RunningTop, RunningTopBoth


def top_rows_cpu(block: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The row kernel on one block holding every key of its rows."""
    top = RunningTop(len(block), k)
    top.merge(block, 0)
    return top.result()


def stable_top(block: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Reference: descending values, ties by ascending index (a stable sort of the negated values)."""
    order = np.argsort(-block, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(block, order, axis=1), order


@pytest.mark.parametrize("width", [5, GROUP - 1, GROUP, 3 * GROUP + 7, 1000])
@pytest.mark.parametrize("k", [1, 2, 5])
def test_the_kernel_gives_the_top_k_of_every_row_in_order(width: int, k: int) -> None:
    generator = torch.Generator().manual_seed(width * 10 + k)
    block = torch.randn(37, width, generator=generator)
    values, indices = top_rows_cpu(block, k)
    expected_values, expected_indices = stable_top(block.numpy(), k)
    np.testing.assert_array_equal(indices.numpy(), expected_indices)
    np.testing.assert_array_equal(values.numpy(), expected_values)
    reference = torch.topk(block, k, dim=1)  # distinct values: torch's order is the same
    assert torch.equal(indices, reference.indices) and torch.equal(values, reference.values)


def test_ties_keep_the_first_index_and_infinities_are_ranked() -> None:
    rows = np.array(
        [
            [0.5, 0.5, 0.1, 0.5, 0.9] + [0.0] * 30,  # equal maxima across groups and within one
            [-np.inf] * 35,  # nothing finite: the first k, in order
            [1.0] + [-np.inf] * 33 + [2.0],
            [0.0] * 17 + [3.0] + [0.0] * 17,
        ],
        dtype=np.float32,
    )
    for k in (1, 3, 4, 12):
        values, indices = top_rows_cpu(torch.from_numpy(rows), k)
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


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("one_pass", [True, False])
def test_both_directions_keep_the_first_of_tied_keys(
    threads: int, one_pass: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Small integer features (exact similarities, many ties, also across blocks of rows and of keys and across
    the threads' parts of the rows): both directions, of every row and of given rows, against a stable sort in
    float64, from one pass and from two searches."""
    monkeypatch.setattr(knn, "KEY_BLOCK", 100)  # 6 groups and 4 keys left
    monkeypatch.setattr(knn, "SHARED_PASS_MIN", 0.0 if one_pass else 9.0)
    generator = torch.Generator().manual_seed(5)
    a = torch.randint(-3, 4, (500, 8), generator=generator).float()
    b = torch.randint(-3, 4, (450, 8), generator=generator).float()
    rows_a = torch.randperm(500, generator=generator)[:120]  # not ascending, as a caller may pass them
    rows_b = torch.sort(torch.randperm(450, generator=generator)[:300]).values
    similarity = (a.double() @ b.double().T).numpy()
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        for k in (1, 5):
            for queries_a, queries_b in ((None, None), (rows_a, rows_b)):
                a_to_b, b_to_a = feature_topk_both(a, b, k, queries_a, queries_b, chunk=64)
                expected = (
                    stable_top(similarity if queries_a is None else similarity[queries_a.numpy()], k),
                    stable_top(similarity.T if queries_b is None else similarity.T[queries_b.numpy()], k),
                )
                for (values, indices), (expected_values, expected_indices) in zip(
                    (a_to_b, b_to_a), expected, strict=True
                ):
                    np.testing.assert_array_equal(indices.numpy(), expected_indices)
                    np.testing.assert_array_equal(values.numpy(), expected_values)
    finally:
        torch.set_num_threads(previous)


@pytest.mark.parametrize("parts", [1, 2, 3, 7])
def test_the_parts_lists_of_the_keys_merge_into_their_top_k(parts: int) -> None:
    """RunningTopBoth over blocks of 40 rows and 50 keys: the keys' lists of each part of the rows, merged, are a
    stable sort's top k, ties across parts included; keys that are not queried and rows that take nothing stay out
    of the results asked for."""
    generator = torch.Generator().manual_seed(parts)
    similarity = torch.randint(-4, 5, (130, 170), generator=generator).float()
    query_rows = np.sort(torch.randperm(130, generator=generator)[:90].numpy())
    query_columns = np.sort(torch.randperm(170, generator=generator)[:150].numpy())
    both = RunningTopBoth(130, 170, 5, parts, query_rows, query_columns)
    for first_row in range(0, 130, 40):
        for first_column in range(0, 170, 50):
            block = similarity[first_row : first_row + 40, first_column : first_column + 50]
            both.merge(block, first_row, first_column)
    (row_values, row_indices), (column_values, column_indices) = both.result()
    for values, indices, block in (
        (row_values[query_rows], row_indices[query_rows], similarity.numpy()[query_rows]),
        (column_values[query_columns], column_indices[query_columns], similarity.numpy().T[query_columns]),
    ):
        expected_values, expected_indices = stable_top(block, 5)
        np.testing.assert_array_equal(indices.numpy(), expected_indices)
        np.testing.assert_array_equal(values.numpy(), expected_values)


def test_one_pass_equals_two_searches_on_unit_features(monkeypatch: pytest.MonkeyPatch) -> None:
    """Unit features as DCRM's: the neighbours and the similarities themselves (the matmul's dot products are
    symmetric here) of two feature_topk calls, for query sets that take the one pass (every row, most rows) and
    one that does not, in keys of several blocks, at one and two threads. A NaN feature takes the two searches."""
    monkeypatch.setattr(knn, "KEY_BLOCK", 700)
    generator = torch.Generator().manual_seed(2)
    a = F.normalize(torch.randn(1500, 32, generator=generator), dim=1)
    b = F.normalize(torch.randn(1800, 32, generator=generator), dim=1)
    most_a = torch.sort(torch.randperm(1500, generator=generator)[:1300]).values
    most_b = torch.randperm(1800, generator=generator)[:1500]  # not ascending, as a caller may pass them
    few_b = torch.randperm(1800, generator=generator)[:100]
    assert 1300 * 1800 + 1500 * 1500 >= knn.SHARED_PASS_MIN * 1500 * 1800 > 100 * 1800 + 100 * 1500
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
    a[3, 0] = float("nan")
    both = feature_topk_both(a, b, 5)
    separate = (feature_topk(a, b, 5), feature_topk(b, a, 5))
    for got, expected in zip(both, separate, strict=True):
        assert torch.equal(got[1], expected[1])


def test_spans_leave_no_short_last_block() -> None:
    assert knn.spans(1000, 300) == [(0, 300), (300, 600), (600, 900), (900, 1000)]  # 100 left: a block of their own
    assert knn.spans(905, 300) == [(0, 300), (300, 600), (600, 905)]  # 5 left join the last block
    assert knn.spans(20, 300) == [(0, 20)] and knn.spans(0, 300) == []


@pytest.mark.parametrize("threads", [1, 2])
def test_a_similarity_does_not_depend_on_where_the_blocks_end(threads: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """Clouds whose last chunk of rows and last block of keys would be 1-11 long (where MKL sums in another
    order): the one pass still gives two searches' values and indices, and a query's similarities do not depend
    on which chunk it falls in (down to chunks of MIN_SIDE rows)."""
    monkeypatch.setattr(knn, "KEY_BLOCK", 700)
    generator = torch.Generator().manual_seed(7)
    a = F.normalize(torch.randn(2 * 256 + 5, 32, generator=generator), dim=1)
    b = F.normalize(torch.randn(2 * 700 + 3, 32, generator=generator), dim=1)
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        both = feature_topk_both(a, b, 5, chunk=256)
        separate = (feature_topk(a, b, 5, chunk=256), feature_topk(b, a, 5, chunk=256))
        for got, expected in zip(both, separate, strict=True):
            assert torch.equal(got[0], expected[0]) and torch.equal(got[1], expected[1])
        alone = feature_topk(a[-40:], b, 5, chunk=256)  # the last 40 queries in a chunk of their own
        assert torch.equal(alone[0], separate[0][0][-40:])
    finally:
        torch.set_num_threads(previous)

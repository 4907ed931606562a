"""FCGF ResUNetBN2C, its hardest-contrastive loss, checkpoints and the inference helper."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.fcgf import (
    CHECKPOINT_VERSION,
    FCGFConfig,
    HardestContrastiveConfig,
    ResUNetBN2C,
    describe,
    hardest_contrastive_loss,
    load_checkpoint,
    positive_pairs,
    save_checkpoint,
)
from pipeline.geometry import random_rigid, transform_points
from pipeline.sparse import SparseTensor, voxelize

SMALL = FCGFConfig(encoder_channels=(8, 16, 16, 24), decoder_channels=(16, 16, 16, 16), out_channels=16)


def scene(seed: int, num_points: int = 4000) -> np.ndarray:
    """(N, 3) float64 points of a small street-like scene: ground, two walls and a few boxes, about 24 m wide."""
    rng = np.random.default_rng(seed)
    n = num_points // 4
    ground = np.c_[rng.uniform(-12, 12, (n, 2)), rng.normal(0, 0.02, n)]
    wall_a = np.c_[rng.uniform(-12, 12, n), np.full(n, -8.0), rng.uniform(0, 4, n)]
    wall_b = np.c_[np.full(n, 9.0), rng.uniform(-8, 8, n), rng.uniform(0, 3, n)]
    centres = rng.uniform(-7, 7, (n // 50, 3)) * [1, 1, 0]
    boxes = (centres[:, None, :] + rng.uniform(0, 1.5, (len(centres), 50, 3))).reshape(-1, 3)
    return np.concatenate([ground, wall_a, wall_b, boxes])


def model_input(points: np.ndarray, config: FCGFConfig = SMALL) -> tuple[SparseTensor, np.ndarray]:
    """Stride-1 tensor of ones on the voxels of points, and one raw point (M, 3) per voxel."""
    coords, _, voxel_to_point = voxelize(points, config.voxel_size)
    return SparseTensor.from_coords(coords, torch.ones(len(coords), 1)), points[voxel_to_point.numpy()]


def test_default_model_has_fcgf_parameter_count() -> None:
    num_parameters = sum(p.numel() for p in ResUNetBN2C(FCGFConfig()).parameters())
    assert abs(num_parameters - 8.76e6) / 8.76e6 < 0.01, num_parameters


def test_forward_gives_unit_features_on_the_input_voxels_deterministically() -> None:
    torch.manual_seed(0)
    model = ResUNetBN2C(SMALL).eval()
    x, _ = model_input(scene(0))
    with torch.no_grad():
        y, y_again = model(x), model(x)
    assert y.stride == 1 and torch.equal(y.coords, x.coords)
    assert y.features.shape == (len(x.coords), SMALL.out_channels)
    torch.testing.assert_close(y.features.norm(dim=1), torch.ones(len(x.coords)))
    assert torch.equal(y.features, y_again.features)


def test_translation_by_a_multiple_of_the_deepest_stride_keeps_features() -> None:
    torch.manual_seed(1)
    model = ResUNetBN2C(SMALL).eval()
    x, _ = model_input(scene(1))
    shift = torch.tensor([0, 8 * 3, -8 * 5, 8])  # voxels; the deepest tensor stride is 8
    shifted = SparseTensor.from_coords(x.coords + shift, x.features)
    with torch.no_grad():
        torch.testing.assert_close(model(shifted).features, model(x).features, rtol=1e-5, atol=1e-6)


def test_positive_pairs_match_brute_force() -> None:
    rng = np.random.default_rng(2)
    src, tgt = rng.uniform(0, 3, (200, 3)), rng.uniform(0, 3, (150, 3))
    distances = np.linalg.norm(src[:, None] - tgt[None], axis=2)
    expected = np.argwhere(distances <= 0.45)
    assert np.array_equal(positive_pairs(src, tgt, 0.45), expected)
    assert positive_pairs(src, tgt + 100.0, 0.45).shape == (0, 2)


def reference_loss(
    f_src: np.ndarray,
    f_tgt: np.ndarray,
    p_src: np.ndarray,
    p_tgt: np.ndarray,
    pairs: np.ndarray,
    config: HardestContrastiveConfig,
) -> float:
    """The loss written out per anchor, for inputs small enough that nothing is sampled."""
    pos = [max(float(((f_src[i] - f_tgt[j]) ** 2).sum()) - config.positive_margin, 0.0) for i, j in pairs]
    directions = []
    for anchors_f, anchors_p, pool_f, pool_p in ((f_src, p_src, f_tgt, p_tgt), (f_tgt, p_tgt, f_src, p_src)):
        column = 0 if anchors_f is f_src else 1
        terms = []
        for anchor in pairs[:, column]:
            far = np.linalg.norm(pool_p - anchors_p[anchor], axis=1) > config.positive_radius_m
            if far.any():
                d = np.sqrt(((pool_f[far] - anchors_f[anchor]) ** 2).sum(1) + 1e-7).min()
                terms.append(max(config.negative_margin - d, 0.0) ** 2)
        directions.append(np.mean(terms))
    return float(np.mean(pos) + np.mean(directions))


def test_loss_matches_a_per_anchor_reference() -> None:
    rng = np.random.default_rng(3)
    p_tgt = rng.uniform(0, 2, (40, 3))
    p_src = p_tgt[:30] + rng.normal(0, 0.05, (30, 3))
    f_src, f_tgt = rng.normal(size=(30, 8)), rng.normal(size=(40, 8))
    pairs = positive_pairs(p_src, p_tgt, 0.45)
    config = HardestContrastiveConfig(num_positive_pairs=10_000, pool_size=10_000)
    f_src_t, f_tgt_t, p_src_t, p_tgt_t, pairs_t = (torch.from_numpy(a) for a in (f_src, f_tgt, p_src, p_tgt, pairs))
    loss = hardest_contrastive_loss(
        f_src_t, f_tgt_t, p_src_t, p_tgt_t, pairs_t, config, torch.Generator().manual_seed(0)
    )
    assert loss.total.item() == pytest.approx(reference_loss(f_src, f_tgt, p_src, p_tgt, pairs, config), rel=1e-9)
    assert loss.total.item() == pytest.approx(loss.positive.item() + loss.negative.item())


def test_the_loss_gradient_is_the_same_on_every_run_on_two_threads() -> None:
    """Anchors repeat (a voxel in several pairs); their gradients are summed in a fixed order (``pipeline.rows``)."""
    rng = np.random.default_rng(4)
    p_tgt = rng.uniform(0, 20, (3000, 3))
    p_src = p_tgt + rng.normal(0, 0.05, (3000, 3))
    pairs = torch.from_numpy(rng.integers(0, 1000, (8192, 2)))
    config = HardestContrastiveConfig(num_positive_pairs=8192, pool_size=512)
    points = (torch.from_numpy(p_src), torch.from_numpy(p_tgt))
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        grads = []
        for _ in range(4):
            features = torch.from_numpy(np.random.default_rng(5).normal(size=(3000, 32))).float().requires_grad_()
            generator = torch.Generator().manual_seed(0)
            loss = hardest_contrastive_loss(features, features, *points, pairs, config, generator)
            grads.append(torch.autograd.grad(loss.total, [features])[0])
    finally:
        torch.set_num_threads(threads)
    assert all(torch.equal(grads[0], other) for other in grads[1:])


def test_loss_is_safe_without_pairs_or_negatives() -> None:
    features = torch.randn(20, 8, requires_grad=True)
    points = torch.zeros(20, 3)
    config = HardestContrastiveConfig()
    no_pairs = hardest_contrastive_loss(
        features, features, points, points, torch.zeros(0, 2, dtype=torch.int64), config, torch.Generator()
    )
    (grad,) = torch.autograd.grad(no_pairs.total, [features])
    assert no_pairs.total.item() == 0.0 and torch.equal(grad, torch.zeros(20, 8))
    # every point at one place: each pool voxel is a positive of every anchor, so no negative term
    pairs = torch.stack([torch.arange(20), torch.arange(20)], dim=1)
    all_positive = hardest_contrastive_loss(features, features, points, points, pairs, config, torch.Generator())
    (grad,) = torch.autograd.grad(all_positive.total, [features])
    assert all_positive.negative.item() == 0.0 and torch.isfinite(grad).all()


def test_loss_decreases_when_overfitting_one_pair() -> None:
    torch.manual_seed(4)
    rng = np.random.default_rng(4)
    world = scene(4, 6000)
    T_tgt_src = random_rigid(rng, max_angle_deg=20.0, max_translation_m=2.0)
    points_tgt = world[rng.permutation(len(world))[:4500]]
    points_src = transform_points(np.linalg.inv(T_tgt_src), world[rng.permutation(len(world))[:4500]])
    x_src, voxels_src = model_input(points_src)
    x_tgt, voxels_tgt = model_input(points_tgt)
    voxels_src_in_tgt = transform_points(T_tgt_src, voxels_src)
    config = HardestContrastiveConfig()
    pairs = torch.from_numpy(positive_pairs(voxels_src_in_tgt, voxels_tgt, config.positive_radius_m))
    points = torch.from_numpy(voxels_src_in_tgt).float(), torch.from_numpy(voxels_tgt).float()
    model = ResUNetBN2C(SMALL).train()
    optimizer = torch.optim.SGD(model.parameters(), lr=0.1, momentum=0.9)

    def loss_value() -> torch.Tensor:
        features_src, features_tgt = model(x_src).features, model(x_tgt).features
        generator = torch.Generator().manual_seed(0)
        return hardest_contrastive_loss(features_src, features_tgt, *points, pairs, config, generator).total

    losses = []
    for _ in range(12):
        optimizer.zero_grad()
        loss = loss_value()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < 0.7 * losses[0], losses


def test_checkpoint_round_trip_gives_identical_outputs(tmp_path: Path) -> None:
    torch.manual_seed(5)
    model = ResUNetBN2C(SMALL)
    x, _ = model_input(scene(5))
    model.train()
    model(x)  # moves the BatchNorm running statistics away from their initial values
    model.eval()
    path = tmp_path / "fcgf.pt"
    save_checkpoint(path, model, extra={"epoch": 3, "note": "test"})
    loaded, extra = load_checkpoint(path)
    assert extra == {"epoch": 3, "note": "test"}
    assert loaded.config == SMALL and not loaded.training
    with torch.no_grad():
        assert torch.equal(loaded(x).features, model(x).features)


def test_bad_checkpoints_raise_clear_errors(tmp_path: Path) -> None:
    model = ResUNetBN2C(SMALL)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match=r"garbage\.pt is not a readable torch checkpoint"):
        load_checkpoint(garbage)
    missing = tmp_path / "missing.pt"
    torch.save({"state_dict": model.state_dict()}, missing)
    with pytest.raises(ValueError, match=r"missing\.pt lacks the checkpoint keys \['schema_version', 'config'\]"):
        load_checkpoint(missing)
    version = tmp_path / "version.pt"
    torch.save({"schema_version": CHECKPOINT_VERSION + 1, "config": {}, "state_dict": {}}, version)
    with pytest.raises(ValueError, match=rf"version\.pt has schema_version {CHECKPOINT_VERSION + 1}"):
        load_checkpoint(version)
    mismatch = tmp_path / "mismatch.pt"
    torch.save(
        {"schema_version": CHECKPOINT_VERSION, "config": FCGFConfig().model_dump(), "state_dict": model.state_dict()},
        mismatch,
    )
    with pytest.raises(ValueError, match=r"mismatch\.pt has a config or state_dict"):
        load_checkpoint(mismatch)
    with pytest.raises(ValueError, match="reserved checkpoint keys"):
        save_checkpoint(tmp_path / "x.pt", model, extra={"config": 1})


def test_describe_returns_voxel_points_features_and_the_raw_mapping() -> None:
    torch.manual_seed(6)
    model = ResUNetBN2C(SMALL).train()
    points = scene(6).astype(np.float32)
    description = describe(model, points, device="cpu")
    num_voxels = len(description.points)
    assert model.training  # restored
    assert description.features.shape == (num_voxels, SMALL.out_channels)
    assert description.features.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(description.features, axis=1), 1.0, rtol=1e-5)
    voxel_of_point = np.floor(points.astype(np.float64) / SMALL.voxel_size)
    voxel_of_representative = np.floor(description.points.astype(np.float64) / SMALL.voxel_size)
    assert np.array_equal(voxel_of_representative[description.point_to_voxel], voxel_of_point)


def test_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="conv1_kernel_size must be odd"):
        FCGFConfig(conv1_kernel_size=4)
    with pytest.raises(ValueError, match="extra"):
        FCGFConfig(channels=3)  # type: ignore[call-arg]

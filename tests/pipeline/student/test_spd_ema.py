"""SPD's masking and loss, and the EMA teacher update, against direct computations."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.fcgf import FCGFConfig, ResUNetBN2C
from pipeline.sparse import SparseTensor
from pipeline.student.ema import copy_into, ema_update
from pipeline.student.spd import SpdConfig, SpdDecoder, masked_context, spd_loss

TINY = FCGFConfig(encoder_channels=(8, 8, 8, 8), decoder_channels=(8, 8, 8, 8), out_channels=8)


def cloud(n: int = 300, channels: int = 8, seed: int = 0) -> SparseTensor:
    rng = np.random.default_rng(seed)
    grid = np.unique(rng.integers(0, 12, size=(n, 3)), axis=0)
    coords = torch.from_numpy(np.concatenate([np.zeros((len(grid), 1), np.int64), grid], axis=1))
    return SparseTensor.from_coords(
        coords, torch.randn(len(grid), channels, generator=torch.Generator().manual_seed(1))
    )


def test_masked_context_zeroes_targets_and_drops_r_channels() -> None:
    features = torch.randn(50, 16) + 5.0  # no exact zeros in the input
    targets = torch.tensor([3, 7, 11])
    config = SpdConfig(drop_channels=4, noise_sigma=0.0)
    context = masked_context(features, targets, config, torch.Generator().manual_seed(0))
    assert torch.all(context[targets] == 0)
    others = torch.ones(50, dtype=torch.bool)
    others[targets] = False
    assert torch.all((context[others] == 0).sum(dim=1) == 4)
    kept = context[others] != 0
    assert torch.equal(context[others][kept], features[others][kept])


def test_prediction_at_a_target_ignores_its_own_feature() -> None:
    """The decoder sees the target's context, never the target: changing its feature changes nothing."""
    x = cloud()
    config = SpdConfig(noise_sigma=0.0, drop_channels=0)
    decoder = SpdDecoder(8, 5, config).eval()
    targets = torch.tensor([0, 10, 20])
    emb = torch.randn(3, 5)
    w = torch.ones(3)
    loss_a = spd_loss(decoder, x, targets, emb, w, torch.Generator().manual_seed(0))
    changed = x.features.clone()
    changed[targets] += 100.0
    loss_b = spd_loss(decoder, x.replace_features(changed), targets, emb, w, torch.Generator().manual_seed(0))
    assert torch.allclose(loss_a, loss_b)


def test_spd_loss_is_the_weighted_smooth_l1_mean_and_can_be_fitted() -> None:
    x = cloud()
    config = SpdConfig(noise_sigma=0.0, drop_channels=0)
    decoder = SpdDecoder(8, 4, config)
    targets = torch.arange(0, 60, 3)
    embeddings = torch.randn(len(targets), 4)
    weights = torch.rand(len(targets))
    generator = torch.Generator().manual_seed(0)
    decoder.eval()
    loss = spd_loss(decoder, x, targets, embeddings, weights, generator)
    context = x.replace_features(masked_context(x.features, targets, config, generator))
    prediction = decoder(context)[targets]
    diff = (prediction - embeddings).abs()
    smooth = torch.where(diff < 0.1, 0.5 * diff**2 / 0.1, diff - 0.05).mean(dim=1)
    assert torch.allclose(loss, (weights * smooth).sum() / weights.sum(), atol=1e-6)
    decoder.train()
    optimizer = torch.optim.Adam(decoder.parameters(), lr=1e-2)
    first = None
    for _ in range(60):
        loss = spd_loss(decoder, x, targets, embeddings, weights, generator)
        first = first if first is not None else loss.item()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert loss.item() < 0.5 * first


def test_l1_variant_is_pointwise_mimicry() -> None:
    x = cloud()
    decoder = SpdDecoder(8, 4, SpdConfig(variant="l1"))
    targets = torch.tensor([1, 2, 3])
    emb = torch.randn(3, 4)
    loss = spd_loss(decoder, x, targets, emb, torch.ones(3), torch.Generator())
    expected = (decoder.pointwise(x.features[targets]) - emb).abs().mean()
    assert torch.allclose(loss, expected)


def test_no_targets_gives_a_zero_that_backpropagates() -> None:
    x = cloud()
    x = x.replace_features(x.features.requires_grad_())
    loss = spd_loss(SpdDecoder(8, 4, SpdConfig()), x, torch.zeros(0, dtype=torch.int64), torch.zeros(0, 4),
                    torch.zeros(0), torch.Generator())  # fmt: skip
    loss.backward()
    assert loss.item() == 0.0


def test_ema_follows_parameters_and_copies_buffers() -> None:
    torch.manual_seed(0)
    teacher, student = ResUNetBN2C(TINY), ResUNetBN2C(TINY)
    for buffer in student.buffers():
        buffer.add_(3)
    before = {k: v.clone() for k, v in teacher.state_dict().items()}
    ema_update(teacher, student, 0.9)
    student_state = student.state_dict()
    for name, param in teacher.named_parameters():
        assert torch.allclose(param, 0.9 * before[name] + 0.1 * student_state[name])
    for name, buffer in teacher.named_buffers():
        assert torch.equal(buffer, student_state[name])
    with pytest.raises(ValueError, match="decay"):
        ema_update(teacher, student, 1.5)
    copy_into(teacher, student)
    assert all(torch.equal(v, student_state[k]) for k, v in teacher.state_dict().items())


@pytest.mark.parametrize("train_mode", [False, True])
def test_the_decoder_on_the_target_rows_equals_the_decoder_everywhere_there(train_mode: bool) -> None:
    x = cloud()
    decoder = SpdDecoder(8, 4, SpdConfig()).double()
    with torch.no_grad():  # non-trivial running statistics for the eval-mode case
        for norm in (decoder.norm1.norm, decoder.norm2.norm):
            norm.running_mean.uniform_(-0.5, 0.5)
            norm.running_var.uniform_(0.5, 2.0)
    decoder.train(train_mode)
    features = x.features.double()
    # BatchNorm takes batch statistics in training mode, so there the rows must be every voxel
    rows = torch.arange(len(features)) if train_mode else torch.tensor([40, 3, 17, 29])
    everywhere = decoder(x.replace_features(features))[rows]
    restricted = decoder.forward_rows(lambda index: features[index], x.manager, rows)
    torch.testing.assert_close(restricted, everywhere, rtol=1e-10, atol=1e-10)

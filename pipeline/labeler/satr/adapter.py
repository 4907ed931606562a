"""SATR's adapter: the residual extractor Phi_g, the reconstruction head f_phi and the refiner Phi_r (paper eqs.
high, recon_loss, low), built fresh for every batch of pairs."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from pipeline.fcgf import BasicBlockBN
from pipeline.labeler.satr.config import SatrConfig
from pipeline.sparse import CoordinateManager, RowMaps, SparseTensor


@dataclass(frozen=True, eq=False)
class SatrOutput:
    """The adapter's outputs on the voxels of all clouds of a batch, stacked."""

    refined: torch.Tensor  # (N, d_geo) F_geo_refined = h_r + f_omega(h_r), not re-normalised (eq. low)
    reconstruction: torch.Tensor | None  # (N, d_sem) f_phi(F_geo + sg(tanh(alpha)) h_g); None without Phi_g


class SatrModule(nn.Module):
    """Residual extractor Phi_g (eq. high), reconstruction head f_phi (eq. recon_loss), refiner Phi_r (eq. low).

    h_g = f_psi(F_sem W_sem - F_geo W_geo) W_out, f_psi one FCGF BasicBlock (two k3 sparse convs + BN, identity
    residual) on the voxel grid; h_r = F_geo + tanh(alpha) sg(h_g); F_refined = h_r + f_omega(h_r), f_omega =
    Linear-ReLU-Linear. alpha and f_omega's last layer start at zero, so the first pass returns F_geo exactly.
    The stop-gradients make L_rec train Phi_g and f_phi only, and the refiner losses train alpha and f_omega only.
    W_sem, W_geo, W_out have no bias (the paper writes them as matrices); f_phi is an affine map d_geo -> d_sem.
    """

    def __init__(self, d_geo: int, d_sem: int | None, config: SatrConfig) -> None:
        super().__init__()
        self.d_geo = d_geo
        self.has_residual = config.use_residual_extractor
        if self.has_residual:
            if d_sem is None:
                raise ValueError("the residual extractor needs F_sem (d_sem); set use_residual_extractor=False")
            width = config.residual_channels
            self.w_sem = nn.Linear(d_sem, width, bias=False)
            self.w_geo = nn.Linear(d_geo, width, bias=False)
            self.f_psi = BasicBlockBN(width, config.bn_momentum)
            self.w_out = nn.Linear(width, d_geo, bias=False)
            self.f_phi = nn.Linear(d_geo, d_sem)
            self.alpha = nn.Parameter(torch.zeros(()))
        self.omega_hidden = nn.Linear(d_geo, config.refiner_hidden)
        self.omega_out = nn.Linear(config.refiner_hidden, d_geo)
        with torch.no_grad():  # zero-init: the first pass is the identity
            self.omega_out.weight.zero_()
            self.omega_out.bias.zero_()

    def forward(
        self, features_geo: torch.Tensor, features_sem: torch.Tensor | None, manager: CoordinateManager | None
    ) -> SatrOutput:
        """features_geo (N, d_geo), features_sem (N, d_sem) on the voxels of ``manager.coords(1)`` (N, 4)."""
        h_g = self.residual(features_geo, features_sem, manager) if self.has_residual else None
        reconstruction = None if h_g is None else self.reconstruct(features_geo, h_g)
        return SatrOutput(refined=self.refine(features_geo, h_g), reconstruction=reconstruction)

    def residual(
        self,
        features_geo: torch.Tensor,
        features_sem: torch.Tensor | None,
        manager: CoordinateManager | None,
        rows: torch.Tensor | None = None,
        maps: RowMaps | None = None,
    ) -> torch.Tensor:
        """h_g (eq. high) at the voxels ``rows`` (R,) int64, default every voxel: (R, d_geo).

        features_geo (N, d_geo), features_sem (N, d_sem) on the voxels of ``manager.coords(1)``; with ``rows`` the
        shared latent space and f_psi are computed only where those rows need them (``BasicBlockBN.forward_rows``;
        ``maps``: its restricted kernel maps at ``rows``, when they are reused).
        """
        if features_sem is None or manager is None:
            raise ValueError("the residual extractor needs features_sem and the voxel coordinates")
        if rows is None:
            return self.w_out(self.f_psi(SparseTensor(self.latent(features_sem, features_geo), 1, manager)).features)
        maps = maps or self.f_psi.row_maps(manager, rows)
        return self.residual_rows(features_sem[maps[0]], features_geo[maps[0]], manager, rows, maps)

    def residual_rows(
        self,
        inputs_sem: torch.Tensor,
        inputs_geo: torch.Tensor,
        manager: CoordinateManager,
        rows: torch.Tensor,
        maps: RowMaps,
    ) -> torch.Tensor:
        """h_g (R, d_geo) at the voxels ``rows``, from F_sem (S, d_sem) and F_geo (S, d_geo) already taken at the
        block's input rows ``maps[0]`` (S,) (an M-step takes them once for all its SGD steps)."""
        return self.w_out(self.f_psi.forward_rows(lambda _: self.latent(inputs_sem, inputs_geo), manager, rows, maps))

    def latent(self, features_sem: torch.Tensor, features_geo: torch.Tensor) -> torch.Tensor:
        """The shared latent space F_sem W_sem - F_geo W_geo, row by row: (S, width)."""
        return self.w_sem(features_sem) - self.w_geo(features_geo)

    def refine(self, features_geo: torch.Tensor, h_g: torch.Tensor | None) -> torch.Tensor:
        """F_refined = h_r + f_omega(h_r), h_r = F_geo + tanh(alpha) sg(h_g) (eq. low), row by row (R, d_geo)."""
        refined_input = self.refiner_input(features_geo, h_g)
        return refined_input + self.omega_out(torch.relu(self.omega_hidden(refined_input)))

    def refine_unit(self, features_geo: torch.Tensor, h_g: torch.Tensor | None) -> torch.Tensor:
        """F_refined L2-normalised, (R, d_geo): what DCRM and the losses read. The values and gradients of
        ``F.normalize(self.refine(...))``, computed REFINE_CHUNK_ROWS rows at a time (``_UnitRefine``)."""
        hidden, out = self.omega_hidden, self.omega_out
        return _UnitRefine.apply(
            self.refiner_input(features_geo, h_g), hidden.weight, hidden.bias, out.weight, out.bias
        )

    def refiner_input(self, features_geo: torch.Tensor, h_g: torch.Tensor | None) -> torch.Tensor:
        """h_r = F_geo + tanh(alpha) sg(h_g), F_geo itself without the residual extractor: (R, d_geo)."""
        return features_geo if h_g is None else features_geo + torch.tanh(self.alpha) * h_g.detach()

    def reconstruct(self, features_geo: torch.Tensor, h_g: torch.Tensor) -> torch.Tensor:
        """f_phi(F_geo + sg(tanh(alpha)) h_g) (eq. recon_loss), row by row: (R, d_sem)."""
        return self.f_phi(features_geo + torch.tanh(self.alpha).detach() * h_g)


REFINE_CHUNK_ROWS = 8192  # rows per block of the refiner: its (rows, refiner_hidden) activations stay in cache
NORM_EPS = 1e-12  # F.normalize's


class _UnitRefine(torch.autograd.Function):
    """normalize(h_r + W_2 relu(W_1 h_r + b_1) + b_2) of rows h_r (R, d), REFINE_CHUNK_ROWS rows at a time.

    The backward recomputes each chunk's hidden activations instead of keeping all of them, so that a chunk's
    (rows, hidden) block is still in cache when it is used; the values are those of autograd through
    ``SatrModule.refine`` and F.normalize.
    """

    @staticmethod
    def forward(
        ctx: Any, rows: torch.Tensor, w1: torch.Tensor, b1: torch.Tensor, w2: torch.Tensor, b2: torch.Tensor
    ) -> torch.Tensor:
        unit, norms = torch.empty_like(rows), rows.new_empty(len(rows))
        for chunk in _chunks(len(rows)):
            hidden = torch.addmm(b1, rows[chunk], w1.T).clamp_min_(0)
            refined = torch.addmm(b2, hidden, w2.T).add_(rows[chunk])
            norms[chunk] = torch.linalg.vector_norm(refined, dim=1)
            torch.div(refined, norms[chunk].clamp_min(NORM_EPS)[:, None], out=unit[chunk])
        ctx.save_for_backward(rows, w1, b1, w2, unit, norms)
        return unit

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad_unit: torch.Tensor) -> tuple[torch.Tensor, ...]:
        rows, w1, b1, w2, unit, norms = ctx.saved_tensors
        grad_unit = grad_unit.contiguous()
        grad_rows = torch.empty_like(rows)
        grad_w1, grad_b1, grad_w2 = torch.zeros_like(w1), torch.zeros_like(b1), torch.zeros_like(w2)
        grad_b2 = rows.new_zeros(w2.shape[0])
        for chunk in _chunks(len(rows)):
            x, g, y, norm = rows[chunk], grad_unit[chunk], unit[chunk], norms[chunk]
            before_relu = torch.addmm(b1, x, w1.T)
            # through the normalisation: (g - y <y, g>) / |z|; where |z| was clamped to eps, g / eps
            radial = (y * g).sum(dim=1, keepdim=True) * (norm > NORM_EPS)[:, None]
            grad_refined = (g - y * radial) / norm.clamp_min(NORM_EPS)[:, None]
            grad_w2.addmm_(grad_refined.T, before_relu.clamp_min(0))
            grad_b2 += grad_refined.sum(dim=0)
            grad_hidden = torch.ops.aten.threshold_backward(grad_refined @ w2, before_relu, 0)  # relu's
            grad_w1.addmm_(grad_hidden.T, x)
            grad_b1 += grad_hidden.sum(dim=0)
            torch.addmm(grad_refined, grad_hidden, w1, out=grad_rows[chunk])  # the identity path plus f_omega's
        return grad_rows, grad_w1, grad_b1, grad_w2, grad_b2


def _chunks(num_rows: int) -> list[slice]:
    return [slice(first, first + REFINE_CHUNK_ROWS) for first in range(0, num_rows, REFINE_CHUNK_ROWS)]


def num_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def build_module(d_geo: int, d_sem: int | None, config: SatrConfig, generator: torch.Generator) -> SatrModule:
    """A freshly initialised adapter on the CPU: PyTorch's default initialisation drawn from a seed taken from
    ``generator``, with the global RNG left as it was (so equal generators give equal modules)."""
    return module_of_seed(d_geo, d_sem, config, module_seed(generator))


def module_seed(generator: torch.Generator) -> int:
    """The seed of a fresh adapter's initialisation, drawn from ``generator``."""
    return int(torch.randint(0, 2**62, (1,), generator=generator))


def module_of_seed(d_geo: int, d_sem: int | None, config: SatrConfig, seed: int) -> SatrModule:
    """The adapter initialised from ``seed`` on the CPU, the global RNG left as it was."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return SatrModule(d_geo, d_sem, config)

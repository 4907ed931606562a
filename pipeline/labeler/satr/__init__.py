"""SATR, semantic-aware teacher refining (SGLM stage 1; paper eqs. high, recon_loss, low, rerank, explore,
full_loss and Algorithm 1; METHOD.md "SGLM stage 1: SATR").

A small adapter (about 0.07 M parameters at d_geo 32, d_sem 512; ``adapter``) is built fresh for every batch of
pairs, trained on that batch alone in an EM loop around DCRM (``em``) on its losses (``losses``), used, and thrown
away. ``batch`` stacks the batch's clouds into the one voxel set the adapter runs on.

The cost follows what the losses use: the E-steps inside the loop query a fixed random sample of voxels per
direction (``query_sample``; candidates are still searched among every voxel), each M-step trains L_rerank on a
random part of that C_hat (``training_queries``) with the refiner evaluated on those queries and their candidate
sets only, and L_rec on a sample of voxels per cloud (``reconstruction_sample``), with Phi_g's sparse block
computed only where those rows need it. With the three set to 0 every voxel is used.

Choices the paper leaves open are fields of ``SatrConfig`` or are stated in the docstrings of the modules.
"""

from pipeline.labeler.satr.adapter import REFINE_CHUNK_ROWS, SatrModule, SatrOutput, build_module, num_parameters
from pipeline.labeler.satr.config import SatrConfig
from pipeline.labeler.satr.em import (
    Refinement,
    SatrDraws,
    SatrPairResult,
    SatrResult,
    draw,
    final_pass,
    refine,
    refine_batch,
)
from pipeline.labeler.satr.losses import (
    pseudo_contrastive_loss,
    reconstruction_loss,
    rerank_terms,
    volume_regulariser,
)

__all__ = [
    "REFINE_CHUNK_ROWS",
    "Refinement",
    "SatrConfig",
    "SatrDraws",
    "SatrModule",
    "SatrOutput",
    "SatrPairResult",
    "SatrResult",
    "build_module",
    "draw",
    "final_pass",
    "num_parameters",
    "pseudo_contrastive_loss",
    "reconstruction_loss",
    "refine",
    "refine_batch",
    "rerank_terms",
    "volume_regulariser",
]

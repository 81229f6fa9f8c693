"""Stage-1 latent world model and the stage-2 latent mapper."""

from wamcore.world.mapper import LatentMapper, LatentMapperSpec
from wamcore.world.model import (
    GaussianPosterior,
    InverseDynamicsTeacher,
    LatentWorldDecoder,
    LatentWorldModel,
    Stage1Output,
    StateGroundingHead,
    WorldModelSpec,
    kl_standard_normal,
    masked_state_l2,
    stage1_loss,
)

__all__ = [
    "GaussianPosterior", "InverseDynamicsTeacher", "LatentMapper", "LatentMapperSpec", "LatentWorldDecoder",
    "LatentWorldModel", "Stage1Output", "StateGroundingHead", "WorldModelSpec", "kl_standard_normal",
    "masked_state_l2", "stage1_loss",
]

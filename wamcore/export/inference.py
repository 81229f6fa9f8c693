"""The inference-only policy: adapter, frozen encoder, world decoder, mapper and expert.

Built from the same classes as :class:`WorldActionPolicy` and with the same module paths,
so the export's keys are the training checkpoint's keys. Modules the export left out
(``pruned``) are not built: the teacher and the state head are simply absent from the world
model; any other pruned path is replaced by a :class:`PrunedModule` that holds nothing and
refuses to run.
"""

from __future__ import annotations

from typing import Iterable

from torch import nn

from wamcore.action.dit import FlowDiTExpert
from wamcore.plugins import build_adapter
from wamcore.policy.config import PolicyConfig
from wamcore.policy.model import WorldActionPolicy
from wamcore.specs import SpecError
from wamcore.vision.encoder import FrozenDINOv3
from wamcore.world.mapper import LatentMapper
from wamcore.world.model import InverseDynamicsTeacher, LatentWorldDecoder, StateGroundingHead, WorldModelSpec


class PrunedModule(nn.Module):
    """Stands where the export removed a training-only module."""

    def __init__(self, path: str):
        super().__init__()
        self.path = path

    def forward(self, *args, **kwargs):
        raise RuntimeError(f"{self.path} is training-only and was removed by the deploy export")

    def extra_repr(self) -> str:
        return f"removed: {self.path}"


class InferenceWorld(nn.Module):
    """The world model at inference: the decoder, plus whatever the export kept."""

    def __init__(self, spec: WorldModelSpec, pruned: set[str]):
        super().__init__()
        self.spec = spec
        if "world.teacher" not in pruned:
            self.teacher = InverseDynamicsTeacher(spec)
        self.decoder = LatentWorldDecoder(spec)
        if spec.state_dim > 0 and "world.state_head" not in pruned:
            self.state_head = StateGroundingHead(spec)

    def parameter_groups(self) -> dict[str, list[str]]:
        groups: dict[str, list[str]] = {}
        for name, _ in self.named_parameters():
            groups.setdefault(name.split(".", 1)[0], []).append(name)
        return groups


class InferencePolicy(WorldActionPolicy):
    """``WorldActionPolicy.predict`` / ``trace`` without the training-only modules."""

    def __init__(self, config: PolicyConfig, pruned: Iterable[str] = ("world.teacher", "world.state_head")):
        nn.Module.__init__(self)
        pruned = set(pruned)
        if "world.decoder" in pruned or any(p in pruned for p in ("adapter", "encoder", "mapper", "expert", "world")):
            raise SpecError(f"pruned modules {sorted(pruned)} remove part of the inference graph")
        self.config = config
        self.adapter = build_adapter(config.backbone, config.layout, config.core_width)
        if self.adapter.core_width != config.core_width:
            raise SpecError(f"adapter aligns to {self.adapter.core_width}, config.core_width is {config.core_width}")
        self.encoder = FrozenDINOv3(config.vision)
        self.world = InferenceWorld(config.world, pruned)
        self.mapper = LatentMapper(config.mapper)
        self.expert = FlowDiTExpert(config.expert)
        self.normalizer = None
        for path in sorted(pruned - {"world.teacher", "world.state_head"}):
            _replace(self, path, PrunedModule(path))
        self.pruned_modules = sorted(pruned)

    def stage2_losses(self, *args, **kwargs):
        raise RuntimeError("an inference-only policy has no teacher: train from the stage-2 checkpoint, not the export")


def _replace(root: nn.Module, path: str, new: nn.Module) -> None:
    parent_path, _, name = path.rpartition(".")
    parent = root.get_submodule(parent_path) if parent_path else root
    if name not in parent._modules:
        raise SpecError(f"pruned module {path!r} does not exist in this architecture")
    parent._modules[name] = new


def build_inference_policy(config: PolicyConfig, pruned: Iterable[str]) -> InferencePolicy:
    return InferencePolicy(config, pruned)


__all__ = ["InferencePolicy", "InferenceWorld", "PrunedModule", "build_inference_policy"]

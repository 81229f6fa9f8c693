"""The backbone adapter interface: a canonical batch in, contextual tokens and query states out.

Everything backbone-specific (chat template, image preprocessing, image arguments,
placeholder tokens, vocabulary handling) lives in a subclass. The base class owns what is
the same for every backbone: validating the batch, the learned query embeddings, injecting
them through ``inputs_embeds``, hidden-size alignment, freeze groups and truncation.
"""

from __future__ import annotations

import fnmatch
import logging
from dataclasses import dataclass, field
from typing import Any, ClassVar, Sequence

import torch
from torch import nn

from wamcore.errors import WamcoreError
from wamcore.specs import BackboneSpec, FreezeSpec, HiddenAlignment, QueryLayout, QuerySlices, SpecError

logger = logging.getLogger(__name__)

MAIN_VIEW = "main"
WRIST_VIEW = "wrist"

#: offset of the alignment projection's seed from ``spec.seed`` (the queries take +1, grown
#: embedding rows +2)
ALIGN_SEED_OFFSET = 4

_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def torch_dtype(name: str) -> torch.dtype:
    return _DTYPES[name]


class BatchError(WamcoreError, ValueError):
    """A canonical batch that does not meet the interface; the message names the field."""


@dataclass
class CanonicalBatch:
    """What every adapter reads.

    ``images`` maps a view name to a uint8 batch (B, H, W, 3). ``view_mask`` maps an
    optional view to a bool (B,) tensor: False means the sample has no image for that view
    (a missing wrist camera), and the adapter leaves that image out of the prompt.
    """

    instructions: list[str]
    images: dict[str, torch.Tensor]
    view_mask: dict[str, torch.Tensor] = field(default_factory=dict)

    @property
    def batch_size(self) -> int:
        return len(self.instructions)

    def validate(self, supported_views: Sequence[str]) -> None:
        if not isinstance(self.instructions, (list, tuple)) or len(self.instructions) == 0:
            raise BatchError("batch.instructions must be a non-empty list of strings")
        for i, text in enumerate(self.instructions):
            if not isinstance(text, str):
                raise BatchError(f"batch.instructions[{i}] must be a str, got {type(text).__name__}")
        if MAIN_VIEW not in self.images:
            raise BatchError(f"batch.images has no {MAIN_VIEW!r} view (got {sorted(self.images)})")
        b = self.batch_size
        for view, img in self.images.items():
            if view not in supported_views:
                raise BatchError(f"batch.images[{view!r}]: unsupported view; this adapter reads {list(supported_views)}")
            if not isinstance(img, torch.Tensor):
                raise BatchError(f"batch.images[{view!r}] must be a torch.Tensor, got {type(img).__name__}")
            if img.dtype != torch.uint8:
                raise BatchError(f"batch.images[{view!r}] must be uint8, got {img.dtype}")
            if img.ndim != 4 or img.shape[-1] != 3:
                raise BatchError(f"batch.images[{view!r}] must have shape (B, H, W, 3), got {tuple(img.shape)}")
            if img.shape[0] != b:
                raise BatchError(
                    f"batch.images[{view!r}] has batch size {img.shape[0]} but there are {b} instructions"
                )
        for view, mask in self.view_mask.items():
            if view == MAIN_VIEW:
                raise BatchError("batch.view_mask cannot mask the main view")
            if view not in self.images:
                raise BatchError(f"batch.view_mask[{view!r}] given but batch.images has no such view")
            if not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool or tuple(mask.shape) != (b,):
                raise BatchError(f"batch.view_mask[{view!r}] must be a bool tensor of shape ({b},)")

    def present(self, view: str, index: int) -> bool:
        """Whether sample ``index`` has an image for ``view``."""
        if view not in self.images:
            return False
        mask = self.view_mask.get(view)
        return True if mask is None else bool(mask[index])

    def select(self, indices: Sequence[int]) -> "CanonicalBatch":
        idx = torch.as_tensor(list(indices), dtype=torch.long)
        return CanonicalBatch(
            instructions=[self.instructions[i] for i in indices],
            images={v: x[idx] for v, x in self.images.items()},
            view_mask={v: m[idx] for v, m in self.view_mask.items()},
        )


@dataclass
class PreparedInputs:
    """What an adapter's ``prepare`` returns: token ids (left-padded, queries at the end),
    their attention mask, and the backbone-specific keyword arguments for the forward."""

    input_ids: torch.Tensor
    attention_mask: torch.Tensor
    model_kwargs: dict[str, Any]


@dataclass
class ReferencePrompt:
    """What the backbone's own transformers processor is called with for a batch (the
    contract suite calls it, loaded from the checkpoint's files, and compares).

    ``text``: one prompt string per sample, with the processor's own image placeholder once
    per present view (in ``supported_views`` order) and the query placeholders as text at
    the end (``TransformersAdapter._query_text()``). ``images``: the images in the layout the
    processor takes (a flat list, or one list per sample), as (H, W, 3) uint8 numpy arrays.
    ``kwargs``: further processor arguments (e.g. ``images_kwargs`` pinning the image size)."""

    text: list[str]
    images: list[Any]
    kwargs: dict[str, Any] = field(default_factory=dict)


@dataclass
class BackboneOutput:
    """Contextual tokens and query states, all at the core width."""

    tokens: torch.Tensor  # (B, L, D)
    attention_mask: torch.Tensor  # (B, L) bool, False at padding
    latent_action_states: torch.Tensor  # (B, num_latent_action, D)
    flow_states: torch.Tensor  # (B, num_flow, D)
    slices: QuerySlices
    backbone_hidden: torch.Tensor | None = None  # (B, L, backbone width), before alignment


class BackboneAdapter(nn.Module):
    """Base of every backbone adapter.

    A subclass sets the class attributes and implements ``build_backbone``,
    ``register_placeholders``, ``prepare``, ``embed_tokens``, ``run_backbone``,
    ``backbone_groups``, ``language_layers`` and ``text_config``.
    """

    name: ClassVar[str]
    backbone_class: ClassVar[str]
    default_model: ClassVar[str]
    default_hidden_size: ClassVar[int]
    supported_views: ClassVar[tuple[str, ...]] = (MAIN_VIEW, WRIST_VIEW)
    #: placeholder tokens of the two query groups; distinct, so no position is told apart by order
    latent_action_token: ClassVar[str] = "<|wam_latent_action|>"
    flow_token: ClassVar[str] = "<|wam_flow|>"
    #: what an instruction longer than ``spec.max_instruction_tokens`` gets: ``"truncate"``
    #: keeps its first ``max_instruction_tokens`` tokens (and logs a warning), ``"error"``
    #: raises a BatchError naming the limit (the contract checks the declared behaviour);
    #: ``spec.instruction_overflow`` overrides it per config
    instruction_overflow: ClassVar[str] = "truncate"
    #: why no transformers processor can serve as this backbone's reference (None: one can,
    #: and ``reference_prompt`` says how to call it); the contract records the reason
    no_reference: ClassVar[str | None] = None

    def __init__(self, spec: BackboneSpec, layout: QueryLayout | None = None, core_width: int | None = None):
        super().__init__()
        if spec.adapter != self.name:
            raise SpecError(f"backbone.adapter is {spec.adapter!r} but this is the {self.name!r} adapter")
        self.spec = spec
        self.layout = layout or QueryLayout()
        # every build path (tiny preset, folder, hub, weights random or supplied) draws from
        # spec.seed and leaves the caller's generator as it was: from_pretrained and
        # _from_config initialise weights from the global generator before loading
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(spec.seed)
            self.backbone = self.build_backbone(spec)
        if spec.num_language_layers is not None:
            self._truncate(spec.num_language_layers)
        hidden = self.backbone_hidden_size()
        self.alignment = HiddenAlignment.resolve(hidden, core_width or hidden, spec.alignment)
        self.align = nn.Identity() if self.alignment.projection == "identity" else self._seeded_linear(
            hidden, self.alignment.core_width, spec.seed + ALIGN_SEED_OFFSET)
        dtype = torch_dtype(spec.dtype)
        gen = torch.Generator().manual_seed(spec.seed + 1)
        std = 0.02
        self.latent_action_queries = nn.Parameter(
            (torch.randn(self.layout.num_latent_action, hidden, generator=gen) * std).to(dtype)
        )
        self.flow_queries = nn.Parameter((torch.randn(self.layout.num_flow, hidden, generator=gen) * std).to(dtype))
        if isinstance(self.align, nn.Linear):
            self.align.to(dtype)
        self.latent_action_token_id, self.flow_token_id = self.register_placeholders()

    @staticmethod
    def _seeded_linear(width_in: int, width_out: int, seed: int) -> nn.Linear:
        """``nn.Linear`` drawn from ``seed`` alone: two builds with one seed agree, and the
        caller's global generator is neither read nor advanced (fork_rng restores it)."""
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            return nn.Linear(width_in, width_out)

    # ------------------------------------------------------------------ instructions

    @property
    def overflow_mode(self) -> str:
        """What an over-limit instruction gets: the config's ``instruction_overflow``, else the class's."""
        return self.spec.instruction_overflow or type(self).instruction_overflow

    def limit_instruction(self, ids: list[int], text: str) -> list[int]:
        """``ids`` (the tokens of ``text``) within ``spec.max_instruction_tokens``: an error, or
        its first tokens with a warning (once per instruction), as :attr:`overflow_mode` says."""
        limit = self.spec.max_instruction_tokens
        if len(ids) <= limit:
            return list(ids)
        if self.overflow_mode == "error":
            raise BatchError(f"instruction {text!r} is {len(ids)} tokens, over backbone.max_instruction_tokens="
                             f"{limit} (raise the limit, or set backbone.instruction_overflow: truncate)")
        warned = self.__dict__.setdefault("_overflow_warned", set())
        if text not in warned and len(warned) < 1000:
            warned.add(text)
            logger.warning("%s: instruction %r is %d tokens, over backbone.max_instruction_tokens=%d; the policy "
                           "reads only its first %d (set backbone.instruction_overflow: error to refuse it)",
                           self.name, text, len(ids), limit, limit)
        return list(ids)[:limit]

    # ------------------------------------------------------------------ subclass duties

    def build_backbone(self, spec: BackboneSpec) -> nn.Module:
        """Build the native transformers model (``from_pretrained`` or the tiny preset) and
        the tokenizer / image processor it needs."""
        raise NotImplementedError

    def register_placeholders(self) -> tuple[int, int]:
        """Make the two placeholder tokens known; return their ids. If the vocabulary has no
        unused rows, grow it and keep the original rows unchanged."""
        raise NotImplementedError

    def prepare(self, batch: CanonicalBatch) -> PreparedInputs:
        """Prompt, images and image arguments for the backbone. Left padding; the query
        placeholders are the last ``layout.num_queries`` positions of every row."""
        raise NotImplementedError

    def embed_tokens(self, input_ids: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def run_backbone(self, prepared: PreparedInputs, inputs_embeds: torch.Tensor) -> torch.Tensor:
        """Last hidden state (B, L, backbone width) through the model's public forward."""
        raise NotImplementedError

    def backbone_groups(self) -> dict[str, list[str]]:
        """Freeze groups of the backbone: group name -> fnmatch patterns over parameter
        names relative to this adapter (e.g. ``backbone.visual.*``)."""
        raise NotImplementedError

    def language_layers(self) -> nn.ModuleList:
        """The decoder layers of the language model (for truncation)."""
        raise NotImplementedError

    def text_config(self) -> Any:
        """The config of the language model (the text tower where the model has one)."""
        raise NotImplementedError

    def original_vocab_size(self) -> int:
        """Rows of the token embedding that came with the checkpoint."""
        raise NotImplementedError

    def save_processor(self, folder: str) -> None:
        """Write tokenizer and image processor files beside a checkpoint (optional)."""

    @classmethod
    def save_tiny_checkpoint(cls, folder: str, hidden_size: int = 32, seed: int = 0) -> str:
        """Write a hub-like folder for the tiny preset with the model class's own
        ``save_pretrained`` (safetensors, config, tokenizer, processor config), such that
        ``BackboneSpec(adapter=name, model=folder, seed=seed)`` gives the same outputs as
        ``tiny_spec(hidden_size, seed=seed)``. The contract tests the ``from_pretrained``
        and ``weights="random"`` paths with it."""
        raise NotImplementedError(f"{cls.__name__}.save_tiny_checkpoint")

    def reference_prompt(self, batch: CanonicalBatch) -> ReferencePrompt | None:
        """The same prompt and images as ``prepare(batch)``, in the form the backbone's own
        transformers processor takes (see :class:`ReferencePrompt`). The contract loads that
        processor from the checkpoint's files (``reference_processor``), runs it, runs the
        model's own forward on its output and compares both with what the adapter prepares
        and what reaches the model. ``None`` (the default): not implemented; an adapter
        whose backbone has no such processor sets ``no_reference`` to the reason instead."""
        return None

    def reference_processor(self, folder: str) -> Any:
        """The backbone's own transformers processor, loaded from the checkpoint folder
        ``folder`` (the default reads the processor class of the folder's ``model_type``
        from transformers and its tokenizer and image processor from the folder's files).
        Override to pass constructor arguments; never build it from class defaults."""
        return load_reference_processor(folder)

    # ------------------------------------------------------------------ shared mechanics

    def backbone_hidden_size(self) -> int:
        return int(self.text_config().hidden_size)

    @property
    def core_width(self) -> int:
        return self.alignment.core_width

    def _truncate(self, keep: int) -> None:
        layers = self.language_layers()
        total = len(layers)
        if keep > total:
            raise SpecError(
                f"backbone.num_language_layers={keep} but the language model has only {total} layers"
            )
        del layers[keep:]
        cfg = self.text_config()
        cfg.num_hidden_layers = keep
        if getattr(cfg, "layer_types", None) is not None:
            cfg.layer_types = list(cfg.layer_types)[:keep]

    def parameter_groups(self) -> dict[str, list[str]]:
        """Every parameter of the adapter, in exactly one named group."""
        patterns = dict(self.backbone_groups())
        patterns["query_embeddings"] = ["latent_action_queries", "flow_queries"]
        patterns["alignment"] = ["align.*"]
        names = [n for n, _ in self.named_parameters()]
        members: dict[str, list[str]] = {g: [] for g in patterns}
        for n in names:
            hit = [g for g, pats in patterns.items() if any(fnmatch.fnmatchcase(n, p) for p in pats)]
            if len(hit) > 1:
                raise SpecError(f"{self.name}: parameter {n!r} matches several groups {hit}")
            if not hit:
                raise SpecError(f"{self.name}: parameter {n!r} belongs to no freeze group")
            members[hit[0]].append(n)
        return {g: m for g, m in members.items() if m}  # e.g. no alignment group at identity

    def apply_freeze(self, freeze: FreezeSpec) -> dict[str, dict[str, int]]:
        """Set ``requires_grad`` from the spec; return per-group counts (for the log)."""
        groups = self.parameter_groups()
        trainable = freeze.resolve(groups)
        params = dict(self.named_parameters())
        for n, flag in trainable.items():
            params[n].requires_grad_(flag)
        return {
            g: {
                "trainable": sum(params[n].numel() for n in names if trainable[n]),
                "frozen": sum(params[n].numel() for n in names if not trainable[n]),
            }
            for g, names in groups.items()
        }

    def query_embeddings(self) -> torch.Tensor:
        first, second = (
            (self.latent_action_queries, self.flow_queries)
            if self.layout.order == "latent_action_first"
            else (self.flow_queries, self.latent_action_queries)
        )
        return torch.cat([first, second], dim=0)

    def forward(self, batch: CanonicalBatch) -> BackboneOutput:
        batch.validate(self.supported_views)
        prepared = self.prepare(batch)
        ids = prepared.input_ids
        b, seq_len = ids.shape
        slices = self.layout.slices(seq_len)
        self._check_placeholders(ids, slices)
        embeds = self.embed_tokens(ids)
        q = self.query_embeddings().to(embeds.dtype)
        n = self.layout.num_queries
        # The queries replace the placeholder rows; concatenation keeps autograd simple.
        embeds = torch.cat([embeds[:, : seq_len - n], q.unsqueeze(0).expand(b, -1, -1)], dim=1)
        hidden = self.run_backbone(prepared, embeds)
        if hidden.shape[:2] != (b, seq_len):
            raise RuntimeError(
                f"{self.name}: backbone returned hidden states of shape {tuple(hidden.shape)}, "
                f"expected ({b}, {seq_len}, ...)"
            )
        aligned = self.align(hidden)
        return BackboneOutput(
            tokens=aligned,
            attention_mask=prepared.attention_mask.bool(),
            latent_action_states=aligned[:, slices.latent_action.as_slice()],
            flow_states=aligned[:, slices.flow.as_slice()],
            slices=slices,
            backbone_hidden=hidden,
        )

    def _check_placeholders(self, ids: torch.Tensor, slices: QuerySlices) -> None:
        la = ids[:, slices.latent_action.as_slice()]
        fl = ids[:, slices.flow.as_slice()]
        if not bool((la == self.latent_action_token_id).all()) or not bool((fl == self.flow_token_id).all()):
            raise RuntimeError(
                f"{self.name}: prepare() must end every row with the query placeholders "
                f"({self.layout.num_queries} positions)"
            )

    # ------------------------------------------------------------------ introspection

    @classmethod
    def describe(cls) -> dict[str, Any]:
        return {
            "name": cls.name,
            "backbone_class": cls.backbone_class,
            "default_model": cls.default_model,
            "hidden_size": cls.default_hidden_size,
            "views": list(cls.supported_views),
        }

    @classmethod
    def tiny_spec(cls, hidden_size: int | None = None, **overrides: Any) -> BackboneSpec:
        return BackboneSpec(adapter=cls.name, preset="tiny", preset_hidden_size=hidden_size, **overrides)


def load_reference_processor(folder: str, **init_kwargs):
    """The transformers processor of the folder's ``model_type``, its tokenizer and image
    processor read from the folder's own files (never from class defaults). Images and text
    only: the video processor, whose class lookup needs torchvision, is left out unless
    ``init_kwargs`` gives one."""
    import inspect

    import transformers
    from transformers import AutoConfig, AutoImageProcessor, AutoTokenizer
    from transformers.models.auto.processing_auto import PROCESSOR_MAPPING_NAMES

    config = AutoConfig.from_pretrained(folder)
    name = PROCESSOR_MAPPING_NAMES.get(config.model_type)
    if not name or not hasattr(transformers, name):
        raise LookupError(f"transformers has no processor for model_type {config.model_type!r} ({folder}); "
                          "override reference_processor, or set no_reference on the adapter with the reason")
    base = getattr(transformers, name)

    class ImageTextProcessor(base):  # type: ignore[misc, valid-type]
        def check_argument_for_proper_class(self, attribute_name, arg):
            if attribute_name == "video_processor":  # None, or a stand-in without torchvision
                return None
            return super().check_argument_for_proper_class(attribute_name, arg)

    ImageTextProcessor.__name__ = f"ImageText{base.__name__}"
    kwargs = {"image_processor": AutoImageProcessor.from_pretrained(folder, backend="pil"),
              "tokenizer": AutoTokenizer.from_pretrained(folder)}
    if "video_processor" in inspect.signature(base.__init__).parameters:
        kwargs["video_processor"] = None
    kwargs.update(init_kwargs)
    from transformers.utils import logging as hf_logging

    verbosity = hf_logging.get_verbosity()
    hf_logging.set_verbosity_error()
    try:
        return ImageTextProcessor(**kwargs)
    finally:
        hf_logging.set_verbosity(verbosity)


def images_for_sample(batch: CanonicalBatch, index: int, views: Sequence[str]) -> list[tuple[str, torch.Tensor]]:
    """The (view, HxWx3 uint8) images of one sample, in the adapter's view order, skipping
    masked views."""
    return [(v, batch.images[v][index]) for v in views if batch.present(v, index)]


def left_pad(rows: Sequence[Sequence[int]], pad_id: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Left-pad token rows to one length; return ids and attention mask."""
    width = max(len(r) for r in rows)
    ids = torch.full((len(rows), width), pad_id, dtype=torch.long)
    mask = torch.zeros((len(rows), width), dtype=torch.long)
    for i, r in enumerate(rows):
        if r:
            ids[i, width - len(r):] = torch.as_tensor(list(r), dtype=torch.long)
            mask[i, width - len(r):] = 1
    return ids, mask


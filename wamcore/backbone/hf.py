"""The adapter duties every backbone built on a transformers model does the same way.

A subclass of :class:`TransformersAdapter` sets ``self.tokenizer`` (a transformers
tokenizer) and ``self.image_processor`` in ``build_backbone`` and inherits: placeholder
registration (grow the table only when an id falls outside it), the original vocabulary
size, the device, instruction and query ids (and the queries as text), the token embedding
and ``save_processor``.
Override any of them where a backbone differs (MiniCPM-V keeps its table frozen, say).
"""

from __future__ import annotations

import torch

from wamcore.adapter import BackboneAdapter
# moved to wamcore.adapter (its default reference_processor calls it; importing it from here made
# the interface import this module back); kept here under its documented name
from wamcore.adapter import load_reference_processor  # noqa: F401
from wamcore.io import atomic_files_into


def init_seeded(build, seed: int):
    """Run ``build()`` with the CPU random state seeded, leaving the caller's state alone."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return build()


class TransformersAdapter(BackboneAdapter):
    """A :class:`~wamcore.adapter.BackboneAdapter` over a transformers model."""

    # -- vocabulary

    def register_placeholders(self) -> tuple[int, int]:
        from transformers import AddedToken

        emb = self.backbone.get_input_embeddings()
        self._original_vocab_size = int(emb.weight.shape[0])
        tokens = [self.latent_action_token, self.flow_token]
        self.tokenizer.add_tokens([AddedToken(t, special=True, normalized=False) for t in tokens], special_tokens=True)
        la, fl = (int(self.tokenizer.convert_tokens_to_ids(t)) for t in tokens)
        if la == fl:
            raise RuntimeError(f"{self.name}: placeholder tokens got the same id {la}")
        if max(la, fl) >= self._original_vocab_size:
            # no unused rows: grow, keeping every original row bitwise (new rows drawn from the seed)
            init_seeded(
                lambda: self.backbone.resize_token_embeddings(len(self.tokenizer), mean_resizing=False),
                self.spec.seed + 2,
            )
        return la, fl

    def original_vocab_size(self) -> int:
        return self._original_vocab_size

    # -- inputs

    @property
    def device(self) -> torch.device:
        return self.backbone.get_input_embeddings().weight.device

    def _instruction_ids(self, text: str) -> list[int]:
        # user text never turns into control tokens (an "<image>" typed in it stays text)
        ids = self.tokenizer(text, add_special_tokens=False, split_special_tokens=True)["input_ids"]
        return self.limit_instruction(list(ids), text)

    def _query_ids(self) -> list[int]:
        la = [self.latent_action_token_id] * self.layout.num_latent_action
        fl = [self.flow_token_id] * self.layout.num_flow
        return la + fl if self.layout.order == "latent_action_first" else fl + la

    def _query_text(self) -> str:
        """The placeholders as text, in query order (for a reference processor's prompt)."""
        return "".join(self.latent_action_token if i == self.latent_action_token_id else self.flow_token
                       for i in self._query_ids())

    def embed_tokens(self, input_ids: torch.Tensor) -> torch.Tensor:
        return self.backbone.get_input_embeddings()(input_ids.to(self.device))

    # -- files

    @classmethod
    def save_tiny_checkpoint(cls, folder: str, hidden_size: int = 32, seed: int = 0) -> str:
        """The default: the tiny preset's own model (``save_pretrained``, safetensors), its
        tokenizer (placeholders included) and image processor, written beside ``folder`` and
        renamed into place. Override it to save the ForConditionalGeneration class a hub
        checkpoint has (the shipped adapters do)."""
        import os

        from wamcore.io import atomic_folder

        folder = os.path.abspath(folder)
        if os.path.exists(folder) and (not os.path.isdir(folder) or os.listdir(folder)):
            raise FileExistsError(f"checkpoint folder {folder} exists and is not empty")
        adapter = cls(cls.tiny_spec(hidden_size=hidden_size, seed=seed))
        with atomic_folder(folder, overwrite=True) as tmp:  # overwrite: only an empty folder gets here
            adapter.backbone.save_pretrained(tmp, safe_serialization=True)
            adapter.save_processor(tmp)
        return folder

    def save_processor(self, folder: str) -> None:
        """Tokenizer (with the placeholders) and image-processor files; each file is
        replaced whole (written in a temporary folder, then moved in)."""
        with atomic_files_into(folder) as tmp:
            self.tokenizer.save_pretrained(tmp)
            self.image_processor.save_pretrained(tmp)



"""The contract suite catches deliberately broken adapters, naming the clause they break.

Each mutant is the real Qwen3-VL adapter (the fastest tiny backbone) with one defect.
"""

import pytest
import torch

from wamcore.adapter import BackboneOutput
from wamcore.contract import ContractSubject, ContractViolation, run_clause
from wamcore.specs import QuerySlice, QuerySlices
from wamcore_qwen3vl.adapter import Qwen3VLAdapter


class OverlappingSlices(Qwen3VLAdapter):
    """Hands the expert flow states that overlap the latent-action positions."""

    def forward(self, batch):
        out = super().forward(batch)
        n = out.tokens.shape[1]
        la = QuerySlice(start=n - 16, stop=n - 8)
        fl = QuerySlice.model_construct(start=n - 12, stop=n - 4)
        bad = QuerySlices.model_construct(latent_action=la, flow=fl, seq_len=n)
        return BackboneOutput(out.tokens, out.attention_mask, out.latent_action_states,
                              out.tokens[:, n - 12 : n - 4], bad, out.backbone_hidden)


class IgnoresQueries(Qwen3VLAdapter):
    """Feeds the placeholder tokens' own embeddings instead of the learned queries."""

    def query_embeddings(self):
        ids = torch.tensor([self.latent_action_token_id] * 8 + [self.flow_token_id] * 8)
        return self.embed_tokens(ids[None])[0].detach()


class BatchDependent(Qwen3VLAdapter):
    """Normalises the query states over the batch (a sample's output depends on its batch-mates)."""

    def forward(self, batch):
        out = super().forward(batch)
        tokens = out.tokens - out.tokens.mean(dim=0, keepdim=True) * 0.5
        s = out.slices
        return BackboneOutput(tokens, out.attention_mask, tokens[:, s.latent_action.as_slice()],
                              tokens[:, s.flow.as_slice()], s, out.backbone_hidden)


class IgnoresFreeze(Qwen3VLAdapter):
    """Reports the freeze spec but trains everything."""

    def apply_freeze(self, freeze):
        counts = super().apply_freeze(freeze)
        for p in self.parameters():
            p.requires_grad_(True)
        return counts


class ClobbersVocabulary(Qwen3VLAdapter):
    """Re-initialises the token embedding while registering its placeholders."""

    def register_placeholders(self):
        ids = super().register_placeholders()
        with torch.no_grad():
            self.backbone.get_input_embeddings().weight.mul_(1.01)
        return ids


class UnsavedState(Qwen3VLAdapter):
    """Keeps part of its state outside the state dict (lost on save and reload)."""

    def __init__(self, spec, layout=None, core_width=None):
        super().__init__(spec, layout, core_width)
        self.offset = torch.randn(1, generator=torch.Generator().manual_seed(spec.seed)).item()

    def forward(self, batch):
        out = super().forward(batch)
        t = out.tokens + self.offset
        s = out.slices
        return BackboneOutput(t, out.attention_mask, t[:, s.latent_action.as_slice()], t[:, s.flow.as_slice()], s,
                              out.backbone_hidden)


class SkipsAlignment(Qwen3VLAdapter):
    """Returns the backbone's width instead of the core width."""

    def forward(self, batch):
        out = super().forward(batch)
        h, s = out.backbone_hidden, out.slices
        return BackboneOutput(h, out.attention_mask, h[:, s.latent_action.as_slice()], h[:, s.flow.as_slice()], s, h)


class AcceptsGarbage(Qwen3VLAdapter):
    """Skips batch validation and pads whatever it is given."""

    def forward(self, batch):
        batch.validate = lambda views: None
        if not batch.instructions:
            batch.instructions.append("")
        return super().forward(batch)


class DetachedOutputs(Qwen3VLAdapter):
    """Cuts the graph, so nothing upstream can learn."""

    def forward(self, batch):
        out = super().forward(batch)
        t, s = out.tokens.detach(), out.slices
        return BackboneOutput(t, out.attention_mask, t[:, s.latent_action.as_slice()], t[:, s.flow.as_slice()], s,
                              out.backbone_hidden)


for cls in (OverlappingSlices, IgnoresQueries, BatchDependent, IgnoresFreeze, ClobbersVocabulary, UnsavedState,
            SkipsAlignment, AcceptsGarbage, DetachedOutputs):
    cls.name = f"qwen3vl-{cls.__name__}"


CASES = [
    (OverlappingSlices, "shapes", 1, "overlaps"),
    (IgnoresQueries, "query_influence", 2, "do not change the query states"),
    (BatchDependent, "batch_independence", 3, "differ by"),
    (IgnoresFreeze, "determinism_gradients", 4, "frozen group"),
    (ClobbersVocabulary, "vocabulary_safety", 5, "original token embedding rows changed"),
    (UnsavedState, "save_reload", 6, "differ after save and reload"),
    (SkipsAlignment, "alignment", 7, "aligned width"),
    (AcceptsGarbage, "bad_input", 8, "empty instruction list"),
    (DetachedOutputs, "training_smoke", 9, "carry no gradient"),
]


@pytest.mark.parametrize("mutant, clause, number, detail", CASES, ids=[c[0].__name__ for c in CASES])
def test_mutant_fails_the_clause_it_breaks(mutant, clause, number, detail):
    with pytest.raises(Exception) as info:
        run_clause(clause, ContractSubject(mutant), examples=3)
    message = str(info.value)
    assert isinstance(info.value, ContractViolation), message
    assert message.startswith(f"contract clause {number} (")
    assert detail in message


def test_the_real_adapter_passes_the_clauses_the_mutants_fail():
    subject = ContractSubject(Qwen3VLAdapter)
    for clause in ("shapes", "batch_independence", "save_reload", "bad_input"):
        run_clause(clause, subject, examples=2)

"""Flow matching and the DiT action expert."""

from wamcore.action.dit import ConditionCache, FlowDiTExpert
from wamcore.action.flops import decoder_flops, expert_chunk_flops, mapper_flops
from wamcore.action.spec import FlowExpertSpec

__all__ = ["ConditionCache", "FlowDiTExpert", "FlowExpertSpec", "decoder_flops", "expert_chunk_flops", "mapper_flops"]

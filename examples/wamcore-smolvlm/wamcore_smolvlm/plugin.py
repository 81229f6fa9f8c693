"""Entry point ``wamcore.adapters: smolvlm``."""

from wamcore.plugins import hookimpl


@hookimpl
def register_adapters(register):
    # imported here, not at module top, so listing plugins does not import transformers
    from wamcore_smolvlm.adapter import SmolVLMAdapter

    register(SmolVLMAdapter)

"""Example wamcore backbone adapter plugin for SmolVLM (transformers ``smolvlm``)."""

__all__ = ["SmolVLMAdapter"]


def __getattr__(name):
    # ``import wamcore_smolvlm`` stays light: torch and transformers load when the adapter is used
    if name == "SmolVLMAdapter":
        from wamcore_smolvlm.adapter import SmolVLMAdapter

        return SmolVLMAdapter
    raise AttributeError(name)

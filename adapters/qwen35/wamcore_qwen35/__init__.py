"""wamcore backbone adapter for Qwen3.5 (transformers ``qwen3_5``)."""

__all__ = ["Qwen35Adapter"]


def __getattr__(name):
    # keep ``import wamcore_qwen35`` light: transformers loads only when the adapter is used
    if name == "Qwen35Adapter":
        from wamcore_qwen35.adapter import Qwen35Adapter

        return Qwen35Adapter
    raise AttributeError(name)

"""wamcore backbone adapter for Qwen3-VL (transformers ``qwen3_vl``)."""

__all__ = ["Qwen3VLAdapter"]


def __getattr__(name):
    # keep ``import wamcore_qwen3vl`` light: transformers loads only when the adapter is used
    if name == "Qwen3VLAdapter":
        from wamcore_qwen3vl.adapter import Qwen3VLAdapter

        return Qwen3VLAdapter
    raise AttributeError(name)

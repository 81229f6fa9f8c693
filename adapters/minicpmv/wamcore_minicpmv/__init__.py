"""wamcore backbone adapter for MiniCPM-V 4.6 (transformers ``minicpmv4_6``)."""

__all__ = ["MiniCPMVAdapter"]


def __getattr__(name):
    # keep ``import wamcore_minicpmv`` light: torch/transformers load on first use
    if name == "MiniCPMVAdapter":
        from wamcore_minicpmv.adapter import MiniCPMVAdapter

        return MiniCPMVAdapter
    raise AttributeError(name)

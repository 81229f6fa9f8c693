"""pluggy entry point (group ``wamcore.adapters``)."""

from wamcore.plugins import hookimpl


@hookimpl
def register_adapters(register):
    from wamcore_minicpmv.adapter import MiniCPMVAdapter

    register(MiniCPMVAdapter)

"""Entry point ``wamcore.adapters: qwen35``."""

from wamcore.plugins import hookimpl


@hookimpl
def register_adapters(register):
    from wamcore_qwen35.adapter import Qwen35Adapter

    register(Qwen35Adapter)

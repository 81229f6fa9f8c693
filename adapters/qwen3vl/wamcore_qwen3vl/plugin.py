"""Entry point ``wamcore.adapters: qwen3vl``."""

from wamcore.plugins import hookimpl


@hookimpl
def register_adapters(register):
    from wamcore_qwen3vl.adapter import Qwen3VLAdapter

    register(Qwen3VLAdapter)

"""Entry point ``wamcore.adapters: yourbackbone``."""

from wamcore.plugins import hookimpl


@hookimpl
def register_adapters(register):
    # imported here so that listing plugins does not import torch or transformers
    from wamcore_yourbackbone.adapter import YourBackboneAdapter

    register(YourBackboneAdapter)

"""Hooks a wamcore plugin may implement."""

import pluggy

hookspec = pluggy.HookspecMarker("wamcore")
hookimpl = pluggy.HookimplMarker("wamcore")


@hookspec
def register_adapters(register):
    """Register backbone adapters: call ``register(AdapterClass)`` once per adapter.

    ``AdapterClass`` subclasses :class:`wamcore.adapter.BackboneAdapter`.
    """

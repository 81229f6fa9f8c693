"""Plugin system: pluggy hooks, entry-point discovery, the adapter registry."""

from wamcore.plugins.hookspecs import hookimpl
from wamcore.plugins.manager import (
    ENV_VAR,
    KNOWN_EXTRAS,
    AdapterInfo,
    PluginFailure,
    UnknownAdapterError,
    build_adapter,
    get_adapter_class,
    list_adapters,
    load_plugins,
    plugin_failures,
    pm,
)

__all__ = [
    "ENV_VAR",
    "KNOWN_EXTRAS",
    "AdapterInfo",
    "PluginFailure",
    "UnknownAdapterError",
    "build_adapter",
    "get_adapter_class",
    "hookimpl",
    "list_adapters",
    "load_plugins",
    "plugin_failures",
    "pm",
]

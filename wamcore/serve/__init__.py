"""Serving an ActionChunkPolicy over a websocket, and the client that evaluates it remotely."""

from wamcore.serve.client import RemotePolicy
from wamcore.serve.server import PolicyServer

__all__ = ["PolicyServer", "RemotePolicy"]

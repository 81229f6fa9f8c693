"""Deploy export: reachability tracing, exact export, verification and the production loader."""

from wamcore.export.manifest import ExportError

__all__ = ["ExportError"]

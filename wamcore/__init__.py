"""wamcore: compact latent world-action robot policies with pluggable backbones."""

__version__ = "0.1.0"

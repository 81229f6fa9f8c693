"""Frozen visual encoder f_psi (DINOv3) and its on-disk feature cache."""

from wamcore.vision.cache import FeatureCache
from wamcore.vision.encoder import FrozenDINOv3, VisionEncoderSpec, encoder_fingerprint, save_tiny_checkpoint

__all__ = ["FeatureCache", "FrozenDINOv3", "VisionEncoderSpec", "encoder_fingerprint", "save_tiny_checkpoint"]

"""Data layer: LeRobot v3.0 datasets, normalisation, and training windows."""

from .lerobot import (
    CODEBASE_VERSION,
    LIBERO_MAIN,
    LIBERO_WRIST,
    DatasetError,
    DuplicateEpisodeError,
    LeRobotDataset,
    LeRobotWriter,
    libero_features,
)
from .normalize import (
    Normalizer,
    NormalizationError,
    NormStats,
    StatsAccumulator,
    check_stats_match,
    compute_stats,
    load_lerobot_stats,
    save_lerobot_stats,
)
from .video import available_encoders

__all__ = [
    "CODEBASE_VERSION", "LIBERO_MAIN", "LIBERO_WRIST", "DatasetError", "DuplicateEpisodeError",
    "LeRobotDataset", "LeRobotWriter", "libero_features", "Normalizer", "NormalizationError", "NormStats",
    "StatsAccumulator", "check_stats_match", "compute_stats", "load_lerobot_stats", "save_lerobot_stats",
    "available_encoders",
]

"""Read and write LeRobot datasets, format v3.0 (the format LIBERO demonstrations are published in).

Layout (v3.0)::

    meta/info.json                         codebase_version, fps, features, path templates, totals
    meta/stats.json                        {feature: {mean, std, min, max, count, q01, q10, q50, q90, q99}}
    meta/tasks.parquet                     task (pandas index) -> task_index
    meta/episodes/chunk-XXX/file-XXX.parquet  one row per episode: length, tasks, dataset_from/to_index,
                                           data/{chunk,file}_index, videos/<key>/{chunk,file}_index,
                                           videos/<key>/{from,to}_timestamp, stats/<feature>/<stat>
    data/chunk-XXX/file-XXX.parquet        frame rows: index, episode_index, frame_index, timestamp,
                                           task_index, observation.state, action, ...
    videos/<key>/chunk-XXX/file-XXX.mp4    one or more episodes back to back

Cameras are either videos (dtype "video", the MP4 files above) or images (dtype "image":
one PNG per frame in the data parquet, a struct<bytes: binary, path: string> column, as
LeRobot and Hugging Face ``datasets.Image`` store them). Both are read exactly: decoded
video frames as the decoder gives them, images pixel for pixel.

The reader accepts any v3.0 dataset (many episodes per file, offsets via from_timestamp).
The writer puts each episode in its own data file and its own video file per camera
(file index = episode index mod chunks_size, chunk index = episode index // chunks_size,
from_timestamp 0). That is a valid v3.0 layout which keeps every commit atomic; LeRobot
merges files only as an optimisation.

Modules: ``format`` (path templates, index features, LIBERO feature names, shared checks),
``reader`` (``LeRobotDataset``), ``writer`` (``LeRobotWriter``). Import from this package.
"""

from .format import *  # noqa: F403 (the names in format.__all__)
from .format import __all__ as _format_names
from .reader import LeRobotDataset
from .writer import LeRobotWriter

__all__ = [*_format_names, "LeRobotDataset", "LeRobotWriter", "recording_digest"]


def recording_digest(root) -> str:
    """sha256 over every file of a LeRobot dataset's ``meta/``, ``data/`` and ``videos/`` (paths and
    bytes, sorted): which recording a policy was trained on, whatever folder it was copied to."""
    import hashlib
    from pathlib import Path

    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"{root}: not a LeRobot dataset (no meta/info.json)")
    h = hashlib.sha256()
    for part in ("meta", "data", "videos"):
        for f in sorted(p for p in (root / part).rglob("*") if p.is_file()):
            h.update(f"{f.relative_to(root).as_posix()}|{f.stat().st_size}|".encode())
            with open(f, "rb") as fh:
                for block in iter(lambda: fh.read(1 << 20), b""):
                    h.update(block)
    return "sha256:" + h.hexdigest()

"""Reads a W&B offline run file (``run-ID.wandb``) back: wandb writes it as a LevelDB-style log
of protobuf ``Record`` messages (32 KiB blocks, 7-byte record headers) and ships no reader."""

from __future__ import annotations

import struct
from pathlib import Path

BLOCK, HEADER = 32768, 7
FULL, FIRST, MIDDLE, LAST = 1, 2, 3, 4


def read_records(path: str | Path) -> list:
    from wandb.proto import wandb_internal_pb2 as pb

    data = Path(path).read_bytes()
    assert data[:4] == b":W&B", f"{path}: not a W&B run file"
    pos, out, buf = HEADER, [], b""  # the file header: ':W&B', magic, version
    while pos + HEADER <= len(data):
        left = BLOCK - pos % BLOCK
        if left < HEADER:  # a block's tail too short for a header is padding
            pos += left
            continue
        _crc, n, kind = struct.unpack("<IHB", data[pos:pos + HEADER])
        if kind == 0 and n == 0:
            pos += left
            continue
        buf += data[pos + HEADER:pos + HEADER + n]
        pos += HEADER + n
        if kind in (FULL, LAST):
            rec = pb.Record()
            rec.ParseFromString(buf)
            out.append(rec)
            buf = b""
    return out


def offline_runs(folder: str | Path) -> list[dict]:
    """Every offline run under ``folder``/wandb, oldest first: id, name, tags, config, history rows, summary."""
    import json

    runs = []
    for f in sorted(Path(folder).glob("wandb/offline-run-*/run-*.wandb")):
        run: dict = {"history": [], "summary": {}, "config": {}}
        for rec in read_records(f):
            kind = rec.WhichOneof("record_type")
            if kind == "run":
                run.update(id=rec.run.run_id, name=rec.run.display_name, tags=list(rec.run.tags),
                           project=rec.run.project)
                run["config"].update({i.key: json.loads(i.value_json) for i in rec.run.config.update})
            elif kind == "config":
                run["config"].update({i.key: json.loads(i.value_json) for i in rec.config.update})
            elif kind == "history":
                run["history"].append({i.key or "/".join(i.nested_key): json.loads(i.value_json)
                                       for i in rec.history.item})
            elif kind == "summary":
                run["summary"].update({i.key or "/".join(i.nested_key): json.loads(i.value_json)
                                       for i in rec.summary.update})
        runs.append(run)
    return runs

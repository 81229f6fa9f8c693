"""``verify_export``: account for every key of the training checkpoint.

- every retained tensor of the export equals the source tensor bitwise (and its hash);
- every key removed as training-only is unread by a freshly recomputed reachability trace;
- every alias equals its retained twin bitwise in the source checkpoint;
- no source key is unaccounted for and the export holds no key the source lacks.

Problems are collected (not stopped at the first) so one run names every bad key.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch

from wamcore.export.accounting import count_table, format_millions, table3
from wamcore.export.export import SourceBuilder, inference_keys, load_source
from wamcore.export.manifest import (
    MANIFEST_FILE, MODEL_FILE, ExportError, bitwise_equal, file_sha256, read_safetensors, tensor_sha256,
)
from wamcore.export.reachability import ALIAS, RETAINED, TRAINING_ONLY, classify, probe_inputs, trace_reachability


@dataclass
class VerifyReport:
    checkpoint: str
    export: str
    problems: list[str] = field(default_factory=list)
    counts: dict = field(default_factory=dict)
    checked: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.problems

    def to_json(self) -> dict:
        return {"ok": self.ok, "checkpoint": self.checkpoint, "export": self.export, "problems": self.problems,
                "checked": self.checked, **self.counts}

    def text(self) -> str:
        c = self.counts
        lines = [f"source   {self.checkpoint}", f"export   {self.export}", ""]
        if c:
            k = c["keys"]
            lines += [
                f"retained tensors, bitwise identical:   {self.checked.get('retained_identical', 0)} / {k[RETAINED]}"
                f"  ({self.checked.get('retained_unread', 0)} kept unread inside kept modules)",
                f"training-only keys, unread by trace:   {self.checked.get('training_only_unread', 0)} / "
                f"{k[TRAINING_ONLY]}  ({format_millions(c['training_only_params'])} parameters)",
                f"alias keys, bitwise equal to twin:     {self.checked.get('alias_identical', 0)} / {k[ALIAS]}",
                f"source keys accounted for:             {self.checked.get('accounted', 0)} / "
                f"{self.checked.get('source_keys', 0)}",
                "",
                table3([("raw policy (training checkpoint)", c["raw_unique_params"]),
                        ("deploy export", c["deploy_unique_params"])]),
                f"(exact: raw {c['raw_unique_params']:,}, deploy {c['deploy_unique_params']:,}, "
                f"change {c['change_pct']:+.2f}%)",
                "",
            ]
        lines.append("OK: every source key is accounted for" if self.ok else
                     f"FAILED: {len(self.problems)} problem(s)\n" + "\n".join(f"  - {p}" for p in self.problems))
        return "\n".join(lines)


def verify_export(checkpoint: str | Path, export: str | Path, *, device: str | torch.device = "cpu",
                  seed: int = 0, build_source: SourceBuilder | None = None,
                  build_inference: Callable | None = None, load: bool = True,
                  trust_remote_code: bool = False) -> VerifyReport:
    from wamcore.export.loader import load_export, read_manifest

    report = VerifyReport(str(checkpoint), str(export))
    bad = report.problems
    export = Path(export)
    manifest = read_manifest(export)  # unreadable manifest: nothing to verify against
    src = load_source(checkpoint, device=device, build=build_source, weights=manifest.source.weights,
                      trust_remote_code=trust_remote_code)
    model_path = export / MODEL_FILE
    if file_sha256(src.weights_path) != manifest.source.model_sha256:
        bad.append(f"{export / MANIFEST_FILE}: source.model_sha256 is not the SHA-256 of "
                   f"{src.weights_path} (export of another checkpoint)")
    try:
        exported = read_safetensors(model_path)
    except ExportError as exc:
        bad.append(str(exc))
        exported = {}

    # recompute the trace; the manifest's claims are checked against it, not trusted
    trace = trace_reachability(src.policy, probe_inputs(src.policy, seed=seed, device=device))
    cls = classify(src.policy, trace)
    source_keys = list(src.tensors)
    claimed = {k: RETAINED for k in manifest.tensors} | {k: e.kind for k, e in manifest.removed.items()}
    both = sorted(set(manifest.tensors) & set(manifest.removed))
    for k in both:
        bad.append(f"{export / MANIFEST_FILE}: key {k!r} is listed as both retained and removed")
    for k in source_keys:
        if k not in claimed:
            bad.append(f"{export / MANIFEST_FILE}: source key {k!r} is unaccounted for (neither retained nor removed)")
    for k in sorted(set(claimed) - set(source_keys)):
        bad.append(f"{export / MANIFEST_FILE}: key {k!r} is not in the source checkpoint")
    for k in sorted(set(exported) - set(manifest.tensors)):
        bad.append(f"{model_path}: extra key {k!r} is not listed as retained in {MANIFEST_FILE}")

    n = dict(retained_identical=0, retained_unread=0, training_only_unread=0, alias_identical=0)
    for k, entry in manifest.tensors.items():
        if k not in src.tensors:
            continue
        if k not in exported:
            if exported or not bad:
                bad.append(f"{model_path}: missing retained key {k!r}")
            continue
        t = exported[k]
        if not bitwise_equal(t, src.tensors[k]):
            bad.append(f"{model_path}: key {k!r} differs from the source checkpoint")
        elif tensor_sha256(t) != entry.sha256:
            bad.append(f"{export / MANIFEST_FILE}: SHA-256 of key {k!r} does not match the tensor")
        else:
            n["retained_identical"] += 1
        if cls.classes.get(k) != RETAINED:
            bad.append(f"{export / MANIFEST_FILE}: key {k!r} is retained but the trace classes it "
                       f"{cls.classes.get(k)!r}")
        if not entry.read:
            n["retained_unread"] += 1
    for k, entry in manifest.removed.items():
        if k not in src.tensors:
            continue
        if entry.kind == TRAINING_ONLY:
            if k in trace.read_keys:
                bad.append(f"{export / MANIFEST_FILE}: key {k!r} was removed as training-only but the inference "
                           "trace reads it")
            elif cls.classes.get(k) != TRAINING_ONLY:
                bad.append(f"{export / MANIFEST_FILE}: key {k!r} removed as training-only, the trace classes it "
                           f"{cls.classes.get(k)!r}")
            else:
                n["training_only_unread"] += 1
        else:
            twin = entry.twin
            if twin is None or twin not in manifest.tensors:
                bad.append(f"{export / MANIFEST_FILE}: alias {k!r} names twin {twin!r}, which is not retained")
            elif not bitwise_equal(src.tensors[k], src.tensors[twin]):
                bad.append(f"{checkpoint}: alias key {k!r} differs from its twin {twin!r}")
            elif cls.twins.get(k) != twin:
                bad.append(f"{export / MANIFEST_FILE}: key {k!r} is not the same tensor as {twin!r} in the policy")
            else:
                n["alias_identical"] += 1
    if sorted(manifest.pruned_modules) != sorted(cls.pruned_modules):
        bad.append(f"{export / MANIFEST_FILE}: pruned_modules {manifest.pruned_modules} differ from the trace's "
                   f"{cls.pruned_modules}")
    if load and not bad:
        try:
            load_export(export, device=device, build=build_inference, trust_remote_code=trust_remote_code)
        except ExportError as exc:
            bad.append(f"production loader: {exc}")
    report.checked = {**n, "source_keys": len(source_keys),
                      "accounted": sum(1 for k in source_keys if k in claimed),
                      "inference_keys": len(inference_keys(cls)), "probes": trace.probes,
                      "loaded": load and not bad}
    report.counts = count_table({k: t.numel() for k, t in src.tensors.items()}, cls.classes)
    return report

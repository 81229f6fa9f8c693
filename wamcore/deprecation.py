"""Renamed config keys: the old name still loads, with a warning naming the new one. Added
fields: a saved config that lacks one reads the value the run had (IMPLIED_BY_ABSENCE)."""

from __future__ import annotations

import json
import warnings
from typing import Any


class WamcoreDeprecationWarning(FutureWarning):
    """A deprecated name that still works (shown by default: users, not only developers, hit it)."""


def rename_keys(data: Any, renamed: dict[str, str], where: str) -> Any:
    """``data`` with each old key of ``renamed`` moved to its new name (a warning each).

    Given under both names is an error: the two could disagree. Anything but a dict is
    returned as it is (pydantic reports it)."""
    if not isinstance(data, dict) or not any(old in data for old in renamed):
        return data
    data = dict(data)
    for old, new in renamed.items():
        if old not in data:
            continue
        if new in data:
            raise ValueError(f"{where}: both {old!r} (its old name) and {new!r} are given; keep only {new!r}")
        warnings.warn(f"{where}.{old} is deprecated, it is now {where}.{new}", WamcoreDeprecationWarning,
                      stacklevel=2)
        data[new] = data.pop(old)
    return data


#: dotted field -> the value a config saved before the field existed was trained and built with.
#: A checkpoint or deploy export whose saved config lacks the field reads this, never today's
#: default: issue 23 gave teacher_input, state_delta_scale and kl_free_bits new defaults as they
#: arrived, and an older stage-2 checkpoint read with them builds a (3, w) teacher time embedding
#: where it holds (2, w). A field added to the policy, data or train config belongs here, at the
#: value that reproduces the code before it (tests/train/test_old_runs.py loads a checkpoint of
#: commit d1a4c1e and lists what it lacks). Fields that change neither what is trained nor what
#: is built (train.loop.RESUME_FREE: health, tracking, logging) read today's default.
IMPLIED_BY_ABSENCE: dict[str, Any] = {
    # 12-15 (merge e4eb28f): LaWAM's teacher and state head became options; before, the only ones
    "policy.world.teacher_joint_attention": False, "policy.world.state_layout": "mlp",
    "policy.world.default_state_category": None,
    "policy.condition_on_subgoal": True,  # 12-15 (72d5e6b): the subgoal ablation
    # 12-21 (4a55328, issue 23): defaults by measurement; before: [h_t, h_t+D] only, raw Delta s,
    # no free bits
    "policy.world.teacher_input": "pair", "policy.world.state_delta_scale": "none",
    "policy.world.kl_free_bits": 0.0,
    # 12-21 (ffb2ec5, c314d5c, ed3b0f1, 7837787): augmentation, sampling temperature, overflow,
    # EMA, loss weights, ensembling, the expert's extra views
    "train.augment.random_shift": 0, "train.augment.color_jitter": 0.0,
    "policy.expert.sample_temperature": 1.0, "policy.backbone.instruction_overflow": None,
    "train.ema.decay": None, "train.ema.warmup": True, "policy.loss.action_weights": None,
    "policy.expert.chunk_ensemble": 0.0, "policy.expert_views": [], "policy.expert.visual_frames": 2,
    "policy.vision.preset_patch_size": None,
    # 12-22 (b0d4310, 34586f0): start-frame sampling, visual standardisation
    "train.sampling.start_frames": 0, "train.sampling.start_weight": 1, "train.sampling.at_gripper_changes": False,
    "policy.expert.visual_standardize": False, "policy.expert.visual_std_floor": 0.1,
    # 12-25 (27a0423): language classifier-free guidance
    "policy.loss.instruction_dropout": 0.0, "policy.expert.guidance_scale": 1.0,
    # 12-25: stage 2 on another run's frozen world model (level 3)
    "train.world_from": None,
    # 12-25: instruction variation in stage 2
    "train.instructions.pattern": None, "train.instructions.templates": [], "train.instructions.probability": 0.0,
    # 12-25: per-episode repeats in sampling (issue 39's balanced layouts)
    "train.sampling.episode_repeats": {},
}


def with_implied_fields(meta: dict[str, Any]) -> dict[str, Any]:
    """A copy of a saved config (a checkpoint's or an export's ``config.json``) with each field of
    IMPLIED_BY_ABSENCE it lacks set to its implied value; sections it lacks, or that are null
    (no ``train`` in an export), stay as they are."""
    out = json.loads(json.dumps(meta))
    for dotted, value in IMPLIED_BY_ABSENCE.items():
        *parents, leaf = dotted.split(".")
        node = out
        for i, part in enumerate(parents):
            if i > 0 and part not in node:
                node[part] = {}  # a section added with the field (train.sampling)
            node = node.get(part)
            if not isinstance(node, dict):
                break
        else:
            node.setdefault(leaf, json.loads(json.dumps(value)))
    return out

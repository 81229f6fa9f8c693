"""Inference feeds exactly what training fed: the views and the image size of the contract."""

import itertools
import re

import numpy as np
import pytest

from wamcore.data.synthetic import build_synthetic_dataset
from wamcore.export.loader import load_policy
from wamcore.policy.presets import tiny_policy_config
from wamcore.policy.runtime import ObservationError
from wamcore.protocol import ObservationBatch
from wamcore.train.config import RunConfig
from wamcore.train.loop import train
from wamcore.train.stages import Stage2Runner


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A stage-2 checkpoint trained one step on 32 px data (the demo test covers an export)."""
    root = tmp_path_factory.mktemp("contract")
    ds = build_synthetic_dataset(root / "ds", lengths=(24, 28), image_size=32, fps=20)
    run = RunConfig.model_validate({
        "policy": tiny_policy_config("qwen3vl").model_dump(mode="json"),
        "data": {"dataset": str(ds), "delta": 4},
        "stage2": {"steps": 1, "batch_size": 2, "output_dir": str(root / "s2"), "checkpoint_every": 1,
                   "allow_random_teacher": True},
    })
    return train(run, Stage2Runner(), progress=False).final_checkpoint


def _obs(views, size=32, b=2):
    rng = np.random.default_rng(0)
    return ObservationBatch(["put the bowl on the plate", "open the drawer"][:b],
                            {v: rng.integers(0, 256, (b, size, size, 3), dtype=np.uint8) for v in views},
                            rng.normal(size=(b, 8)).astype(np.float32), [f"ep{i}" for i in range(b)], np.arange(b))


def test_inference_reads_exactly_the_trained_views(trained):
    policy = load_policy(trained)
    for r in range(0, 2):
        for present in itertools.combinations(["main", "wrist", "side"], r + 1):
            missing = sorted({"main", "wrist"} - set(present))
            if not missing:
                continue
            expected = rf"lacks the view\(s\) {re.escape(repr(missing))}.*trained on \['main', 'wrist'\]"
            with pytest.raises(ObservationError, match=expected):
                policy.predict(_obs(present))
    assert policy.predict(_obs(["main", "wrist"])).shape == (2, 8, 7)
    # a view training never saw is not passed on
    assert sorted(policy.canonical(_obs(["main", "wrist", "side"])).images) == ["main", "wrist"]
    assert sorted(policy.observation.views) == ["main", "wrist"]
    assert policy.metadata()["image_hw"] == {"main": [32, 32], "wrist": [32, 32]}


@pytest.mark.parametrize("size", [24, 64])
def test_another_image_size_is_an_error_naming_the_view(trained, size):
    policy = load_policy(trained)
    with pytest.raises(ObservationError, match=rf"images\['main'\] have shape \[2, {size}, {size}, 3\].*"
                                               r"\(B, 32, 32, 3\)"):
        policy.predict(_obs(["main", "wrist"], size=size))


def _at(obs, steps):
    return ObservationBatch(obs.instructions, obs.images, obs.state, obs.episode_ids, np.asarray(steps))


def test_chunk_ensemble_blends_the_steps_the_last_chunk_covered(trained):
    """expert.chunk_ensemble = w: a replan's steps that the episode's previous chunk covered are
    (1 - w) new + w previous; the rest, a new episode and w = 0 are the policy's own chunks."""
    plain = load_policy(trained)
    blended = load_policy(trained)
    w = 0.25
    cfg = blended.policy.config
    blended.policy.config = cfg.model_copy(update={"expert": cfg.expert.model_copy(update={"chunk_ensemble": w})})
    # (the same as load_policy(..., inference={"chunk_ensemble": w}), tested below)
    assert blended.config.expert.chunk_ensemble == w
    obs = _obs(["main", "wrist"])
    first, second = plain.predict(_at(obs, [0, 0])), plain.predict(_at(obs, [3, 0]))
    b_first, b_second = blended.predict(_at(obs, [0, 0])), blended.predict(_at(obs, [3, 0]))
    np.testing.assert_array_equal(b_first, first)  # nothing to blend with yet
    h = first.shape[1]
    # episode 0 replanned 3 steps on: its first h - 3 steps overlap the previous chunk
    np.testing.assert_allclose(b_second[0, : h - 3], (1 - w) * second[0, : h - 3] + w * first[0, 3:], rtol=1e-6)
    np.testing.assert_array_equal(b_second[0, h - 3:], second[0, h - 3:])
    np.testing.assert_array_equal(b_second[1], second[1])  # episode 1 asked again at the same step
    assert not np.allclose(second[0, : h - 3], first[0, 3:])  # the blend did change something
    blended.reset(["ep0"])
    np.testing.assert_array_equal(blended.predict(_at(obs, [6, 6]))[0], plain.predict(_at(obs, [6, 6]))[0])


def test_chunk_ensemble_is_validated():
    from wamcore.action import FlowExpertSpec

    base = dict(backbone_width=8, feature_dim=8, num_visual_tokens=4, hidden=8, heads=2, layers=3)
    assert FlowExpertSpec(**base).chunk_ensemble == 0.0
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match="chunk_ensemble"):
            FlowExpertSpec(**base, chunk_ensemble=bad)


def test_inference_fields_are_set_at_load_and_recorded(trained):
    from wamcore.eval.policies import resolve_policy
    from wamcore.policy.runtime import with_inference

    p = resolve_policy(str(trained), weights="raw", inference={"sample_temperature": 0.0, "chunk_ensemble": 0.5})
    assert p.policy.expert.spec.sample_temperature == 0.0 and p.config.expert.chunk_ensemble == 0.5
    assert p.metadata()["inference"]["sample_temperature"] == 0.0
    assert p.metadata()["inference"]["chunk_ensemble"] == 0.5
    obs = _obs(["main", "wrist"])
    # temperature 0: the chunk no longer depends on the (episode, step) noise; at 1 it does
    cold, warm = load_policy(trained, inference={"sample_temperature": 0.0}), load_policy(trained)
    np.testing.assert_allclose(cold.predict(_at(obs, [5, 5])), cold.predict(_at(obs, [9, 9])), rtol=1e-5, atol=1e-6)
    assert not np.allclose(warm.predict(_at(obs, [5, 5])), warm.predict(_at(obs, [9, 9])))
    with pytest.raises(ValueError, match=r"inference fields \['lr'\]"):
        with_inference(p.config, {"lr": 1.0})
    with pytest.raises(ValueError, match="chunk_ensemble"):
        load_policy(trained, inference={"chunk_ensemble": 2.0})
    with pytest.raises(ValueError, match="apply to a checkpoint or export folder"):
        resolve_policy("zero", inference={"sample_temperature": 0.0})

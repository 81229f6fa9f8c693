"""The CPU recipe's parts that need no simulator: replay baseline, held-out check logic, frame
cache, DataLoader workers, the subgoal ablation, honest inputs, the cpu preset and the recipe config."""

from __future__ import annotations

import dataclasses
import functools
import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from wamcore.data.lerobot import LIBERO_MAIN, LIBERO_WRIST, LeRobotDataset, LeRobotWriter, libero_features
from wamcore.data.synthetic import synthetic_episode
from wamcore.data.windows import ChunkWindowDataset, DecodedFrames, FramePairDataset, WindowConfig, WindowConfigError
from wamcore.eval.placements import coincidences, distance
from wamcore.eval.policies import ReplayPolicy, resolve_policy
from wamcore.eval.spec import EvalSpec, get_preset, learn_spec, paper_spec, upstream_max_steps
from wamcore.adapter import CanonicalBatch
from wamcore.protocol import ObservationBatch

INSTR = ("pick up the soup", "pick up the butter")
OBJECTS = ("soup_1", "basket_1", "butter_1")


def _placement(rng):
    return {n: [float(rng.uniform(-0.3, 0.3)), float(rng.uniform(-0.3, 0.3)), 0.02, 0.0] for n in OBJECTS}


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """Four episodes shaped like ``wamcore record``'s, with placement metadata."""
    root = tmp_path_factory.mktemp("rec") / "ds"
    rng = np.random.default_rng(0)
    w = LeRobotWriter(root, fps=20, features=libero_features(32), robot_type="panda", resume=False)
    placements = []
    for i, n in enumerate((20, 26, 18, 30)):
        ep = synthetic_episode(n, 32, seed=i)
        p = _placement(rng)
        placements.append(p)
        w.add_episode(ep, task=INSTR[i % 2], key=f"libero_object/{i % 2}/{i // 2}",
                      extra={"success": True, "task_id": i % 2, "placement_kind": "wide", "placement_seed": 1000,
                             "placement": json.dumps(p)})
    w.finalize()
    return root, placements


def _obs(instrs, steps, poses=None):
    b = len(instrs)
    return ObservationBatch(instructions=list(instrs), images={"main": np.zeros((b, 8, 8, 3), np.uint8)},
                            state=np.zeros((b, 8), np.float32), episode_ids=[f"e/{i}" for i in range(b)],
                            steps=np.asarray(steps), privileged=None if poses is None else
                            [{"object_poses": p} for p in poses])


# --------------------------------------------------------------------------- replay baseline


@settings(max_examples=25, deadline=None)
@given(step=st.integers(0, 40), horizon=st.integers(1, 12))
def test_replay_first_returns_the_demo_actions_and_holds_still_after(recording, step, horizon):
    root, _ = recording
    pol = ReplayPolicy(root, "first", horizon=horizon)
    ds = LeRobotDataset(root)
    acts = ds.column("action")
    out = pol.predict(_obs([INSTR[1]], [step]))
    lo, hi = ds.episode_range(1)  # the first episode of INSTR[1]
    for k in range(horizon):
        if lo + step + k < hi:
            np.testing.assert_array_equal(out[0, k], acts[lo + step + k])
        else:
            np.testing.assert_array_equal(out[0, k, :6], 0.0)
            assert out[0, k, 6] == acts[hi - 1, 6]
    assert pol.chosen["e/0"] == 1


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_replay_nearest_picks_the_closest_placement_of_the_same_instruction(recording, seed):
    root, placements = recording
    pol = ReplayPolicy(root, "nearest", horizon=4)
    assert pol.metadata()["privileged_extractor"] == "wamcore.eval.placements:object_poses"
    query = _placement(np.random.default_rng(seed))
    pol.predict(_obs([INSTR[0]], [0], [query]))
    same = [i for i in range(4) if i % 2 == 0]
    want = min(same, key=lambda i: (distance(placements[i], query), i))
    assert pol.chosen["e/0"] == want
    pol.reset(["e/0"])
    assert "e/0" not in pol.chosen


def test_replay_through_resolve_policy_and_bad_refs(recording, tmp_path):
    root, _ = recording
    assert resolve_policy(f"replay:{root}:first", horizon=8).mode == "first"
    assert resolve_policy(f"replay:{root}", horizon=8).mode == "nearest"
    with pytest.raises(ValueError, match="not a dataset folder"):
        resolve_policy(f"replay:{tmp_path / 'missing'}:first")
    with pytest.raises(ValueError, match="no demonstration of the instruction"):
        ReplayPolicy(root, "first").predict(_obs(["stack the bowls"], [0]))
    with pytest.raises(ValueError, match="no object poses"):
        ReplayPolicy(root, "nearest").predict(_obs([INSTR[0]], [0]))


# --------------------------------------------------------------------------- held-out check logic


def _hits(seed: int, shift: float) -> list[str]:
    rng = np.random.default_rng(seed)
    ref = _placement(rng)
    moved = {n: list(v) for n, v in ref.items()}
    moved[OBJECTS[seed % 3]][0] += shift
    assert distance(moved, ref) == pytest.approx(shift, abs=1e-9)
    hits = coincidences([{"key": "k", "task": 0, "placement": moved}], {("libero_object", 0): [ref],
                                                                         ("libero_object", 1): [moved]}, tol=0.01)
    return [h["eval_key"] for h in hits]


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 10_000),
       shift=st.floats(0.0, 0.05).filter(lambda s: abs(s - 0.01) > 2e-6))  # the boundary is tested below
def test_coincidence_is_the_largest_object_displacement_within_tol(seed, shift):
    assert _hits(seed, shift) == (["libero_object/0/0"] if shift < 0.01 else [])


@pytest.mark.parametrize("seed", range(40))
def test_coincidence_boundary_is_inclusive_at_the_micrometre(seed):
    # x + 0.01 - x is 0.00999... or 0.01000...1 depending on x: the answer must not depend on it
    assert _hits(seed, 0.01) == _hits(seed, 0.0100004) == ["libero_object/0/0"]
    assert _hits(seed, 0.0099996) == ["libero_object/0/0"] and _hits(seed, 0.010002) == []


def test_distance_needs_shared_objects():
    with pytest.raises(ValueError, match="share no object"):
        distance({"a": [0, 0]}, {"b": [0, 0]})


# --------------------------------------------------------------------------- eval spec


def test_spec_placements_left_out_when_unset_and_round_trip():
    from wamcore.eval.placements import PlacementSpec

    assert "placements" not in paper_spec().model_dump(mode="json")
    s = EvalSpec.model_validate({**learn_spec().model_dump(mode="json"), "placements": {"seed": 1234}})
    assert s.model_dump(mode="json")["placements"]["seed"] == 1234
    assert EvalSpec.model_validate_json(s.model_dump_json()) == s
    with pytest.raises(ValueError, match="seed"):
        PlacementSpec(seed=7)  # the evaluation's seed range


def test_slot_shuffling_is_only_for_anchored_objects_and_reaches_the_record_spec():
    from wamcore.eval.placements import PlacementSpec
    from wamcore.learn.recipe import RecipeSize, record_spec

    with pytest.raises(ValueError, match=r"placements.shuffle: \['milk_1'\] are not in placements.anchored"):
        PlacementSpec(anchored=("basket_1",), shuffle=("milk_1",))
    with pytest.raises(ValueError, match="names an object twice"):
        PlacementSpec(anchored=("milk_1",), shuffle=("milk_1", "milk_1"))
    with pytest.raises(ValueError, match="shuffle_fraction"):
        PlacementSpec(anchored=("milk_1",), shuffle=("milk_1",), shuffle_fraction=1.5)
    size = RecipeSize(anchored=("basket_1", "milk_1", "butter_1"), shuffle=("milk_1", "butter_1"), shuffle_fraction=0.25)
    p = record_spec(size).placements
    assert p.shuffle == ("milk_1", "butter_1") and p.shuffle_fraction == 0.25
    assert record_spec(RecipeSize()).placements.shuffle == ()  # off unless asked
    with pytest.raises(ValueError, match=r"placements.shuffle_derange: needs at least two objects"):
        PlacementSpec(anchored=("milk_1",), shuffle=("milk_1",), shuffle_derange=True)
    with pytest.raises(ValueError, match="shuffle_derange"):
        record_spec(RecipeSize(anchored=("milk_1",), shuffle=("milk_1",), shuffle_derange=True))
    assert record_spec(size.model_copy(update={"shuffle_derange": True})).placements.shuffle_derange
    assert not record_spec(size).placements.shuffle_derange  # a plain permutation unless asked


def test_robot_joint_noise_is_bounded_and_reaches_the_record_spec():
    from wamcore.eval.placements import PlacementSpec
    from wamcore.learn.recipe import SIZES, RecipeSize, record_spec

    for bad in (-0.01, 0.5):
        with pytest.raises(ValueError, match="robot_joint_noise"):
            PlacementSpec(robot_joint_noise=bad)
        with pytest.raises(ValueError, match="robot_joint_noise"):
            RecipeSize(robot_joint_noise=bad)
    assert record_spec(RecipeSize(robot_joint_noise=0.02)).placements.robot_joint_noise == 0.02
    assert record_spec(SIZES["cpu_official_style"]).placements.robot_joint_noise == 0.0  # state 0's arm


def test_a_recipe_with_a_bad_placement_field_fails_before_any_work(tmp_path):
    from wamcore.learn.recipe import SIZES, run_recipe

    bad = SIZES["ci"].model_copy(update={"shuffle": ("milk_1",)})  # not anchored
    with pytest.raises(ValueError, match="placements.shuffle"):
        run_recipe(tmp_path / "r", bad, steps=("record",), progress=False)
    assert not (tmp_path / "r").exists()


@given(st.sampled_from(["libero_object", "libero_spatial", "libero_goal", "libero_10", "libero_90"]),
       st.sampled_from(["", "_swap", "_lan", "_object", "_with_mug"]))
def test_libero_pro_variants_take_their_standard_suites_budget(base, suffix):
    from wamcore.eval.spec import UPSTREAM_MAX_STEPS

    assert upstream_max_steps(base + suffix) == UPSTREAM_MAX_STEPS[base]


def test_learn_preset_names_libero_pro_suites_with_the_paper_keys():
    from wamcore.eval.keys import all_keys
    from wamcore.eval.libero_env import resolve_tasks

    spec = get_preset("learn")
    assert [s.name for s in spec.suites] == ["libero_object", "libero_object_swap"]
    assert spec.seed == paper_spec().seed and spec.trials_per_task == 50
    tasks = resolve_tasks(spec)
    assert [(t.suite, t.task) for t in tasks] == [("libero_object", 0), ("libero_object_swap", 0)]
    assert tasks[0].instruction == tasks[1].instruction
    keys = all_keys(spec, tasks)
    assert len(keys) == 100 and keys[0] == ("libero_object", 0, 0) and keys[-1] == ("libero_object_swap", 0, 49)
    assert {s.name for s in paper_spec().suites} == {"libero_10", "libero_object", "libero_goal", "libero_spatial"}


# --------------------------------------------------------------------------- frame cache and workers


def test_decoded_frames_answer_like_the_video_and_windows_match(recording, tmp_path):
    root, _ = recording
    ds = LeRobotDataset(root)
    cache = DecodedFrames(ds, [LIBERO_MAIN, LIBERO_WRIST], tmp_path / "fc", image_size=16)
    files = sorted(p.name for p in (tmp_path / "fc").iterdir())
    assert len(files) == 2 and all(f.endswith(".npy") for f in files)
    for ep in range(ds.num_episodes):
        n = ds.episode_length(ep)
        idx = np.arange(n)
        from wamcore.data.windows import _resize

        want = np.stack([_resize(f, 16) for f in ds.video_frames(LIBERO_MAIN, ep, idx)])
        np.testing.assert_array_equal(cache.video_frames(LIBERO_MAIN, ep, idx), want)
        with pytest.raises(IndexError):
            cache.video_frames(LIBERO_MAIN, ep, [n])
    win = WindowConfig(horizon=8, delta=4, image_size=16)
    a, b = ChunkWindowDataset(ds, win), ChunkWindowDataset(ds, win, frames=cache)
    pa, pb = FramePairDataset(ds, 4, image_size=16), FramePairDataset(ds, 4, image_size=16, frames=cache)
    for i in range(0, len(a), 7):
        x, y = a[i], b[i]
        for v in x["images"]:
            assert torch.equal(x["images"][v], y["images"][v])
        assert torch.equal(x["future_image"], y["future_image"]) and torch.equal(x["actions"], y["actions"])
    for i in range(0, len(pa), 9):
        assert torch.equal(pa[i]["future_images"]["main"], pb[i]["future_images"]["main"])
    again = DecodedFrames(ds, [LIBERO_MAIN], tmp_path / "fc", image_size=16)  # reuses the file
    assert sorted(p.name for p in (tmp_path / "fc").iterdir()) == files and again.image_size == 16
    with pytest.raises(WindowConfigError, match="image_size"):
        ChunkWindowDataset(ds, WindowConfig(horizon=8, delta=4, image_size=32), frames=cache)


def test_dataloader_workers_give_the_same_batches_as_the_main_process(recording):
    from wamcore.train.config import TrainSpec
    from wamcore.train.loop import step_batches

    ds = ChunkWindowDataset(LeRobotDataset(recording[0]), WindowConfig(horizon=4, delta=2))
    spec = TrainSpec(steps=6, batch_size=4, seed=3, output_dir="unused")
    main = list(step_batches(ds, range(2, 6), spec, rank=1, local_batch=2, num_workers=0))
    workers = list(step_batches(ds, range(2, 6), spec, rank=1, local_batch=2, num_workers=2))
    assert len(main) == len(workers) == 4
    for a, b in zip(main, workers):
        assert a["instruction"] == b["instruction"] and torch.equal(a["frame_index"], b["frame_index"])
        assert torch.equal(a["images"]["main"], b["images"]["main"]) and torch.equal(a["actions"], b["actions"])


# --------------------------------------------------------------------------- ablation and honest inputs


def _tiny_policy(condition_on_subgoal=True, seed=0, **overrides):
    from wamcore.policy.model import WorldActionPolicy
    from wamcore.policy.presets import tiny_policy_config

    torch.manual_seed(seed)
    cfg = tiny_policy_config("qwen3vl", condition_on_subgoal=condition_on_subgoal, **overrides)
    return WorldActionPolicy(cfg).eval()


def _canonical(seed=0, b=2):
    from wamcore.adapter import CanonicalBatch

    g = torch.Generator().manual_seed(seed)
    imgs = {v: torch.randint(0, 255, (b, 32, 32, 3), generator=g, dtype=torch.uint8) for v in ("main", "wrist")}
    return CanonicalBatch(["pick up the soup"] * b, imgs), torch.randn(b, 8, generator=g)


@pytest.mark.parametrize("ablate", [False, True])
def test_subgoal_ablation_cuts_the_world_decoder_out_of_the_actions(ablate):
    pol = _tiny_policy(condition_on_subgoal=not ablate)
    with torch.no_grad():  # the expert's output layers start at zero: give it weights that read its inputs
        for p in pol.expert.parameters():
            p.add_(0.2 * torch.randn_like(p))
    obs, state = _canonical()
    noise = torch.randn(2, pol.config.action.horizon, 7, generator=torch.Generator().manual_seed(1))
    before = pol.predict(obs, state, noise=noise)
    with torch.no_grad():
        for p in pol.world.decoder.parameters():
            p.add_(torch.randn_like(p))
        for p in pol.mapper.parameters():
            p.add_(torch.randn_like(p))
    after = pol.predict(obs, state, noise=noise)
    if ablate:
        torch.testing.assert_close(before, after, rtol=0, atol=0)
        tr = pol.trace(obs, state, noise=noise)
        assert tr.h_hat.abs().sum() > 0  # the subgoal is still computed (and trained), just not read
    else:
        assert not torch.allclose(before, after)


def test_ablated_flow_loss_sends_no_gradient_to_the_world_decoder():
    from wamcore.policy.model import Stage2Batch

    # even with the subgoal target undetached, the ablated expert reads no h_hat
    pol = _tiny_policy(condition_on_subgoal=False, loss={"detach_subgoal_conditioning": False}).train()
    with torch.no_grad():
        for p in pol.expert.parameters():
            p.add_(0.2 * torch.randn_like(p))
    obs, state = _canonical()
    h = pol.config.action.horizon
    batch = Stage2Batch(obs=obs, state=state, actions=torch.randn(2, h, 7),
                        action_mask=torch.ones(2, h, dtype=torch.bool),
                        future_image=obs.images["main"], future_valid=torch.ones(2, dtype=torch.bool))
    losses = pol.stage2_losses(batch, generator=torch.Generator().manual_seed(0))
    losses["flow"].backward()
    grads = [p.grad for p in pol.world.decoder.parameters()]
    assert all(g is None or g.abs().sum() == 0 for g in grads)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in pol.expert.parameters())


@functools.lru_cache(maxsize=1)
def _perturbed_policy():
    pol = _tiny_policy()
    with torch.no_grad():
        g = torch.Generator().manual_seed(5)
        for p in pol.parameters():
            p.add_(0.2 * torch.randn(p.shape, generator=g))
    return pol


def _learned(cls=None):
    """A LearnedPolicy whose weights all moved off their initial values (the expert's zero-initialised
    output and gates included), so its actions can depend on whatever it reads."""
    from wamcore.data.normalize import NormStats, Normalizer
    from wamcore.policy.runtime import LearnedPolicy

    pol = _perturbed_policy()
    stats = {k: NormStats(mean=np.zeros(d), std=np.ones(d), min=-np.ones(d), max=np.ones(d), q01=-np.ones(d),
                          q10=-np.ones(d), q50=np.zeros(d), q90=np.ones(d), q99=np.ones(d), count=1)
             for k, d in (("action", 7), ("observation.state", 8))}
    return (cls or LearnedPolicy)(pol, Normalizer("mean_std", stats))


def _check_reads_only_its_inputs(lp, seed: int) -> None:
    """Images (each view), state and instruction change the actions; privileged state and the
    harness's extra fields do not."""
    rng = np.random.default_rng(seed)

    def obs(**change):
        images = {v: np.random.default_rng(seed).integers(0, 255, (1, 32, 32, 3), np.uint8) for v in ("main", "wrist")}
        base = dict(instructions=["pick up the soup"], images=images,
                    state=np.random.default_rng(seed + 1).normal(size=(1, 8)).astype(np.float32),
                    episode_ids=["libero_object/0/0"], steps=np.array([0]))
        return ObservationBatch(**{**base, **change})

    ref = lp.predict(obs())
    flipped = {v: 255 - obs().images[v] for v in ("main", "wrist")}
    for name, o in (("main image", obs(images={**obs().images, "main": flipped["main"]})),
                    ("wrist image", obs(images={**obs().images, "wrist": flipped["wrist"]})),
                    ("state", obs(state=obs().state + 1.0)), ("instruction", obs(instructions=["pick up the milk"]))):
        assert np.abs(lp.predict(o) - ref).max() > 1e-3, f"the actions ignore the {name}"
    told = obs(privileged=[{"object_poses": {"soup": rng.normal(size=4).tolist()}, "qpos": rng.normal(size=58)}],
               extra={"suite": ["libero_object_swap"], "task": [int(rng.integers(10))],
                      "episode": [int(rng.integers(50))]})
    np.testing.assert_array_equal(lp.predict(told), ref, err_msg="privileged state or extra fields changed the actions")


def _cheating_policy_classes():
    from wamcore.policy.runtime import LearnedPolicy

    # each feeds what it should not read into the network's own inputs, so an untrained policy
    # (zero-initialised expert output) hides it and only a policy that reads its inputs shows it

    class ReadsPrivilegedPose(LearnedPolicy):
        """Puts the target object's pose from simulator state into the state vector."""

        def predict(self, obs):
            if obs.privileged:
                obs = dataclasses.replace(obs, state=obs.state.copy())
                for i, p in enumerate(obs.privileged):
                    obs.state[i, :4] = np.asarray(p["object_poses"]["soup"][:4], np.float32)
            return super().predict(obs)

    class ReadsSuiteName(LearnedPolicy):
        """Tells the backbone which perturbation the harness says it faces."""

        def predict(self, obs):
            suites = obs.extra.get("suite")
            if suites:
                obs = dataclasses.replace(obs, instructions=[f"{t} ({s})" for t, s in zip(obs.instructions, suites)])
            return super().predict(obs)

    return ReadsPrivilegedPose, ReadsSuiteName


@pytest.mark.parametrize("seed", [0, 1])
def test_learned_policy_reads_only_images_state_and_instruction(seed):
    """Privileged simulator state and the harness's extra fields never change the actions, of a
    policy whose actions do depend on its images, state and instruction."""
    lp = _learned()
    assert "privileged_extractor" not in lp.metadata() and "extra_fields" not in lp.metadata()  # so none is given
    _check_reads_only_its_inputs(lp, seed)


@pytest.mark.parametrize("mutant", [0, 1], ids=["reads_privileged_pose", "reads_suite_name"])
def test_the_honest_inputs_check_rejects_a_cheating_policy(mutant):
    lp = _learned(_cheating_policy_classes()[mutant])
    with pytest.raises(AssertionError, match="privileged state or extra fields changed the actions"):
        _check_reads_only_its_inputs(lp, 3)


@pytest.mark.parametrize("mutant", [0, 1], ids=["reads_privileged_pose", "reads_suite_name"])
def test_an_untrained_policy_hides_the_cheat(mutant):
    # why the check perturbs the weights: the old test's untrained policy gives the same actions
    from wamcore.data.normalize import NormStats, Normalizer

    stats = {k: NormStats(mean=np.zeros(d), std=np.ones(d), min=-np.ones(d), max=np.ones(d), q01=-np.ones(d),
                          q10=-np.ones(d), q50=np.zeros(d), q90=np.ones(d), q99=np.ones(d), count=1)
             for k, d in (("action", 7), ("observation.state", 8))}
    blind = _cheating_policy_classes()[mutant](_tiny_policy(), Normalizer("mean_std", stats))
    obs = ObservationBatch(instructions=["pick up the soup"],
                           images={v: np.full((1, 32, 32, 3), 90, np.uint8) for v in ("main", "wrist")},
                           state=np.zeros((1, 8), np.float32), episode_ids=["libero_object/0/0"], steps=np.array([0]))
    told = dataclasses.replace(obs, privileged=[{"object_poses": {"soup": [0.3, -0.2, 0.9, 1.0]}}],
                               extra={"suite": ["libero_object_swap"]})
    np.testing.assert_array_equal(blind.predict(told), blind.predict(obs))


def test_the_honest_inputs_check_rejects_a_policy_blind_to_its_inputs():
    # the untrained policy: zero-initialised expert output, so its actions are its noise alone
    from wamcore.data.normalize import NormStats, Normalizer
    from wamcore.policy.runtime import LearnedPolicy

    stats = {k: NormStats(mean=np.zeros(d), std=np.ones(d), min=-np.ones(d), max=np.ones(d), q01=-np.ones(d),
                          q10=-np.ones(d), q50=np.zeros(d), q90=np.ones(d), q99=np.ones(d), count=1)
             for k, d in (("action", 7), ("observation.state", 8))}
    with pytest.raises(AssertionError, match="the actions ignore the main image"):
        _check_reads_only_its_inputs(LearnedPolicy(_tiny_policy(), Normalizer("mean_std", stats)), 3)


def test_training_samples_carry_only_camera_state_instruction_inputs(recording):
    """What a stage-2 step feeds the model: images of the policy views, the 8-D state, the
    instruction; actions and the future frame are targets; nothing of the placement metadata."""
    from wamcore.policy.model import Stage2Batch

    ds = LeRobotDataset(recording[0])
    sample = ChunkWindowDataset(ds, WindowConfig(horizon=4, delta=2))[3]
    assert set(sample) == {"images", "future_image", "future_valid", "state", "actions", "action_mask",
                           "delta_state", "instruction", "episode_index", "frame_index"}
    assert set(sample["images"]) == {"main", "wrist"} and sample["state"].shape == (8,)
    from wamcore.data.windows import collate

    b = Stage2Batch.from_collated(collate([sample]))
    assert set(b.obs.images) == {"main", "wrist"} and b.obs.instructions == [ds.episode_task(sample["episode_index"])]


# --------------------------------------------------------------------------- preset and recipe


def test_cpu_preset_sits_between_tiny_and_paper():
    from wamcore.policy.presets import cpu_policy_config, paper_policy_config, tiny_policy_config

    t, c, p = tiny_policy_config("qwen3vl"), cpu_policy_config(), paper_policy_config("qwen3vl")
    for get in (lambda x: x.core_width, lambda x: x.expert.hidden, lambda x: x.world.width,
                lambda x: x.action.horizon, lambda x: x.world.num_tokens):
        assert get(t) <= get(c) <= get(p)
    assert c.backbone.adapter == "qwen3vl" and c.condition_on_subgoal
    assert cpu_policy_config(condition_on_subgoal=False).condition_on_subgoal is False


LIBERO_SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")


@pytest.mark.parametrize("preset", ["tiny", "cpu"])
def test_presets_read_every_libero_instruction_whole(preset, caplog):
    from wamcore.eval.libero_env import _suite
    from wamcore.plugins import build_adapter
    from wamcore.policy.presets import cpu_policy_config, tiny_policy_config

    cfg = (cpu_policy_config() if preset == "cpu" else tiny_policy_config("qwen3vl")).backbone
    adapter = build_adapter(cfg)
    texts = {_suite(s).get_task(i).language for s in LIBERO_SUITES for i in range(_suite(s).n_tasks)}
    counts = {t: len(adapter.tokenizer(t, add_special_tokens=False)["input_ids"]) for t in texts}
    longest = max(counts, key=counts.get)
    assert counts[longest] == 88 and counts[longest] <= cfg.max_instruction_tokens, (longest, counts[longest])
    with caplog.at_level("WARNING", logger="wamcore.adapter"):
        ids = adapter.prepare(CanonicalBatch([longest], {"main": torch.zeros(1, 32, 32, 3, dtype=torch.uint8)}))
    assert longest in adapter.tokenizer.decode(ids.input_ids[0]) and not caplog.records


def test_instruction_overflow_warns_once_or_is_an_error_where_configured(caplog):
    from wamcore.adapter import BatchError
    from wamcore.plugins import build_adapter
    from wamcore.specs import BackboneSpec

    batch = CanonicalBatch(["pick up the alphabet soup and place it in the basket"] * 2,
                           {"main": torch.zeros(2, 32, 32, 3, dtype=torch.uint8)})
    adapter = build_adapter(BackboneSpec(adapter="qwen3vl", preset="tiny", max_instruction_tokens=32))
    with caplog.at_level("WARNING", logger="wamcore.adapter"):
        adapter.prepare(batch)
        adapter.prepare(batch)
    (rec,) = caplog.records  # once per instruction, not per call
    assert "is 52 tokens, over backbone.max_instruction_tokens=32" in rec.getMessage()
    assert "'pick up the alphabet soup and place it in the basket'" in rec.getMessage()
    strict = build_adapter(BackboneSpec(adapter="qwen3vl", preset="tiny", max_instruction_tokens=32,
                                        instruction_overflow="error"))
    with pytest.raises(BatchError, match=r"52 tokens, over backbone.max_instruction_tokens=32"):
        strict.prepare(batch)
    fits = CanonicalBatch(["pick up the soup"], {"main": torch.zeros(1, 32, 32, 3, dtype=torch.uint8)})
    assert strict.prepare(fits).input_ids.shape[0] == 1


def test_recipe_config_ablation_differs_only_in_the_flag_and_folder(tmp_path):
    from wamcore.learn.recipe import SIZES, eval_spec, record_spec, run_config

    a, b = run_config(tmp_path, SIZES["cpu"]), run_config(tmp_path, SIZES["cpu"], ablate_subgoal=True)
    da, db = a.model_dump(mode="json"), b.model_dump(mode="json")
    assert da["data"] == db["data"] and da["stage1"] == db["stage1"]
    assert da["stage2"]["seed"] == db["stage2"]["seed"] and da["stage2"]["steps"] == db["stage2"]["steps"]
    assert da["stage2"]["output_dir"] != db["stage2"]["output_dir"]
    pa, pb = dict(da["policy"]), dict(db["policy"])
    assert (pa.pop("condition_on_subgoal"), pb.pop("condition_on_subgoal")) == (True, False)
    pa.pop("name"), pb.pop("name")
    assert pa == pb
    rec, ev = record_spec(SIZES["cpu"]), eval_spec(SIZES["cpu"])
    assert rec.placements is not None and ev.placements is None and rec.placements.seed >= 1000
    assert rec.policy_image_size == ev.policy_image_size and rec.render_size == ev.render_size
    assert {s.name for s in ev.suites} == {"libero_object", "libero_object_swap"}


def test_recipe_trains_both_stages_from_a_recording_and_resumes(recording, tmp_path):
    """stage1 + stage2 of the recipe (cpu preset, frame cache, one DataLoader worker) on a
    recording; a rerun finds the finished checkpoints and trains nothing more."""
    import shutil

    from wamcore.train.loop import checkpoints
    from wamcore.learn.recipe import SIZES, run_recipe

    out = tmp_path / "recipe"
    shutil.copytree(recording[0], out / "dataset")
    size = SIZES["ci"].model_copy(update={"num_workers": 1})
    first = run_recipe(out, size, steps=("stage1", "stage2"), progress=False)
    ckpts = checkpoints(out / "train" / "stage2")
    assert [p.name for p in ckpts][-1] == f"step-{size.stage2_steps:08d}"
    assert np.isfinite(first["stage2_subgoal"]["loss"]) and list((out / "frame_cache").glob("*.npy"))
    saved = json.loads((ckpts[-1] / "config.json").read_text())
    assert saved["policy"]["condition_on_subgoal"] is True and saved["data"]["frame_cache"]
    lines = (out / "train" / "stage2" / "metrics.jsonl").read_text().splitlines()
    run_recipe(out, size, steps=("stage1", "stage2"), progress=False)
    assert (out / "train" / "stage2" / "metrics.jsonl").read_text().splitlines() == lines
    # the ablation stopped at a checkpoint step: the same run's prefix, then continued to the end
    with pytest.raises(ValueError, match="stage2_stop_at=3"):
        run_recipe(out, size, steps=("stage2",), ablate_subgoal=True, progress=False, stage2_stop_at=3)
    run_recipe(out, size, steps=("stage2",), ablate_subgoal=True, progress=False, stage2_stop_at=2)
    assert [p.name for p in checkpoints(out / "train_no_subgoal" / "stage2")] == ["step-00000002"]
    run_recipe(out, size, steps=("stage2",), ablate_subgoal=True, progress=False, stage2_stop_at=2)  # nothing more
    assert [p.name for p in checkpoints(out / "train_no_subgoal" / "stage2")] == ["step-00000002"]
    run_recipe(out, size, steps=("stage2",), ablate_subgoal=True, progress=False)
    abl = checkpoints(out / "train_no_subgoal" / "stage2")[-1]
    assert abl.name == f"step-{size.stage2_steps:08d}"
    assert json.loads((abl / "config.json").read_text())["policy"]["condition_on_subgoal"] is False
    # rung 3 on the trained checkpoint, through the CLI: every 5th frame of the held-out pair
    from wamcore.cli.main import main

    report = tmp_path / "open_loop.json"
    assert main(["learn", "open-loop", str(ckpts[-1]), "--dataset", str(out / "dataset"), "--episodes", "val",
                 "--val-episodes", "2", "--every", "5", "--json-out", str(report), "--no-progress"]) == 0
    got = json.loads(report.read_text())
    ds = LeRobotDataset(out / "dataset")
    assert got["episodes"] == [2, 3]
    assert got["frames"] == sum(-(-ds.episode_length(e) // 5) for e in (2, 3))
    assert len(got["mse_policy"]) == 7 and all(np.isfinite(got["mse_policy"])) and got["ratio"]["all"] > 0


def test_learn_cli_names_the_bad_field(tmp_path, capsys):
    from wamcore.cli.main import main
    from wamcore.data.synthetic import build_synthetic_dataset

    assert main(["learn", "run", "--out", str(tmp_path / "r"), "--steps", "record", "bogus"]) == 2
    assert "unknown ['bogus']" in capsys.readouterr().err
    assert main(["learn", "run", "--out", str(tmp_path / "r"), "--size", "huge"]) == 2
    assert "--size 'huge'" in capsys.readouterr().err
    bad = tmp_path / "size.json"
    bad.write_text(json.dumps({"demos_per_task": 0}))
    assert main(["learn", "run", "--out", str(tmp_path / "r"), "--size", str(bad), "--steps", "check"]) == 2
    assert "demos_per_task" in capsys.readouterr().err
    plain = build_synthetic_dataset(tmp_path / "plain", lengths=(12,), image_size=16, fps=20)
    assert main(["learn", "check-placements", str(plain)]) == 2
    assert "no placement metadata" in capsys.readouterr().err


# --------------------------------------------------------------------------- open-loop action error (rung 3)


class _ConstantPolicy:
    def __init__(self, action):
        self.action = np.asarray(action, np.float32)

    def predict(self, obs):
        return np.broadcast_to(self.action, (obs.batch_size, 8, 7)).copy()


@settings(max_examples=6, deadline=None)
@given(every=st.integers(1, 7), actions=st.integers(1, 8))
def test_open_loop_error_is_zero_for_the_recorded_actions_and_one_for_the_mean(recording, every, actions):
    """The replay of each episode's own actions scores 0 (and agrees on every gripper sign); the
    mean action scores ratio 1; the counts cover exactly the selected frames inside the episodes."""
    from wamcore.eval.open_loop import open_loop_error

    ds = LeRobotDataset(recording[0])
    mean = ds.column("action").mean(0)
    own = open_loop_error(ReplayPolicy(recording[0], "first", horizon=8), ds, [0, 1], mean_action=mean,
                          actions=actions, every=every)
    assert own["mse_policy"] == [0.0] * 7 and own["ratio"]["all"] == 0.0
    assert own["gripper_sign_agreement"]["policy"] == 1.0
    lengths = [ds.episode_length(e) for e in (0, 1)]
    assert own["frames"] == sum(-(-n // every) for n in lengths)
    assert own["actions_compared"] == sum(min(actions, n - t) for n in lengths for t in range(0, n, every))
    base = open_loop_error(_ConstantPolicy(mean), ds, [0, 1, 2, 3], mean_action=mean, actions=actions, every=every)
    assert base["ratio"]["all"] == pytest.approx(1.0) and base["mse_policy"] == base["mse_mean_action"]
    other = open_loop_error(ReplayPolicy(recording[0], "first", horizon=8), ds, [2, 3], mean_action=mean,
                            actions=actions, every=every)
    assert other["ratio"]["all"] > 0  # episode 2 replays episode 0's actions: not its own


def test_open_loop_error_names_a_bad_policy_output(recording):
    from wamcore.eval.open_loop import open_loop_error

    ds = LeRobotDataset(recording[0])

    class Short(_ConstantPolicy):
        def predict(self, obs):
            return np.zeros((obs.batch_size, 2, 7), np.float32)

    with pytest.raises(ValueError, match=r"expected \(\d+, >= 8, 7\)"):
        open_loop_error(Short(np.zeros(7)), ds, [0], mean_action=np.zeros(7))
    with pytest.raises(ValueError, match="mean_action has shape"):
        open_loop_error(Short(np.zeros(7)), ds, [0], mean_action=np.zeros(6))


def test_success_vs_steps_counts_each_checkpoint_and_baseline(tmp_path):
    from wamcore.learn.recipe import plot_success_vs_steps

    def folder(path, outcomes):
        path.mkdir(parents=True)
        path.joinpath("results.jsonl").write_text("".join(
            json.dumps({"suite": s, "task": 0, "episode": i, "success": ok, "steps": 1, "error": None}) + "\n"
            for s, oks in outcomes.items() for i, ok in enumerate(oks)))

    folder(tmp_path / "eval" / "subgoal" / "step-00001000", {"libero_object": [1, 0, 0, 0], "libero_object_swap": [0, 0]})
    folder(tmp_path / "eval" / "subgoal" / "step-00003000", {"libero_object": [1, 1, 1, 0], "libero_object_swap": [1, 0]})
    folder(tmp_path / "eval" / "no_subgoal" / "step-00003000", {"libero_object": [1, 1, 0, 0]})
    folder(tmp_path / "eval" / "replay_first", {"libero_object": [1, 1, 1, 0], "libero_object_swap": [0, 0]})
    with pytest.raises(RuntimeError, match="no evaluated checkpoint"):
        plot_success_vs_steps(tmp_path / "elsewhere")
    got = plot_success_vs_steps(tmp_path)
    data = json.loads((tmp_path / "success_vs_steps.json").read_text())
    assert [(p["step"], p["successes"], p["episodes"]) for p in data["points"]["subgoal/libero_object"]] == \
        [(1000, 1, 4), (3000, 3, 4)]
    assert data["points"]["no_subgoal/libero_object"][0]["success_rate"] == 0.5
    assert data["baselines"] == {"replay_first/libero_object": 0.75, "replay_first/libero_object_swap": 0.0}
    assert (tmp_path / "success_vs_steps.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and got["png"]


def test_own_spec_is_the_recording_over_its_training_placements():
    """Rung 2: the recording's own placements (same seed, anchors, yaw range, jitter), cameras on,
    the held-out last episodes left out; the recording levers reach the placement spec."""
    from wamcore.learn.recipe import DEFAULT_STEPS, STEPS, RecipeSize, own_spec, record_spec

    size = RecipeSize(demos_per_task=6, val_episodes=1, yaw_range=0.0, jitter=0.02, anchored=("basket_1",))
    rec, own = record_spec(size), own_spec(size)
    assert own.placements == rec.placements and rec.placements.yaw_range == 0.0 and rec.placements.jitter == 0.02
    assert own.trials_per_task == 5 and own.render_cameras and own.suites == rec.suites
    assert own.policy_image_size == rec.policy_image_size and own.seed == rec.seed
    assert record_spec(RecipeSize()).placements.yaw_range == pytest.approx(np.pi / 6)  # the default is unchanged
    assert "own" in STEPS and "own" not in DEFAULT_STEPS
    with pytest.raises(ValueError, match="leaves no training placement"):
        own_spec(RecipeSize(demos_per_task=2, val_episodes=2))
    with pytest.raises(ValueError, match="one task"):
        own_spec(RecipeSize(tasks=(0, 1)))
    with pytest.raises(ValueError, match="yaw_range"):
        RecipeSize(yaw_range=4.0)


def _measured():
    from wamcore.learn.recipe import MEASURED

    return [(n, f) for n, f in MEASURED.items() if f is not None]  # the others: tests/learn/test_protocol.py


@pytest.mark.parametrize("name, folder", _measured())
def test_the_named_recipe_sizes_are_the_measured_ones(name, folder):
    # each named size gives exactly the run config its committed result was trained with (its size
    # file plus its --set items, recipe.json), and the result's size file reads back to it
    from pathlib import Path

    from wamcore.learn.recipe import SIZES, RecipeSize, record_spec, run_config

    measured = Path(__file__).resolve().parents[2] / "results" / "learn" / folder
    recipe = json.loads((measured / "recipe.json").read_text())
    saved = json.loads((measured / "train" / "stage2" / "run_config.json").read_text())
    out = Path(saved["data"]["dataset"]).parent  # the run's --out, as the saved paths name it
    mine = run_config(out, SIZES[name]).model_dump(mode="json")
    # what is recorded too, not only what is trained: the placements for both; for cpu the whole
    # size file (noise injection included), where constant_lr was run with --set items on top of
    # its file; the evaluation-only fields may differ (the recipe lets them change between calls)
    loose = {"eval_checkpoints", "curve_trials", "video_fps", "sim_workers", "num_workers"}
    size_file = RecipeSize.model_validate(json.loads((measured / "size.json").read_text()))
    assert record_spec(SIZES[name]) == record_spec(size_file)
    if name == "cpu":
        assert SIZES[name].model_dump(exclude=loose) == size_file.model_dump(exclude=loose)
    as_run = run_config(out, RecipeSize.model_validate(json.loads((measured / "size.json").read_text())),
                        overrides=recipe["overrides"]).model_dump(mode="json")
    from wamcore.train.loop import config_changes

    for section in ("policy", "data", "stage1", "stage2"):
        # fields added since it ran compare at the value it was trained with
        key = "train" if section.startswith("stage") else section
        assert config_changes({key: saved[section]}, {key: mine[section]}) == {}, section
        assert mine[section] == as_run[section], section
    assert recipe["backbone"] == "qwen3vl"


def test_own_step_without_a_checkpoint_names_the_folder(tmp_path):
    from wamcore.learn.recipe import SIZES, run_recipe

    with pytest.raises(RuntimeError, match="no stage-2 checkpoint to evaluate"):
        run_recipe(tmp_path / "r", SIZES["ci"], steps=("own",), progress=False)


def test_a_later_recipe_call_with_other_settings_is_an_error_and_keeps_recipe_json(tmp_path):
    from wamcore.errors import ConfigError
    from wamcore.learn.recipe import SIZES, run_recipe

    out = tmp_path / "r"
    with pytest.raises(RuntimeError, match="no stage-2 checkpoint"):
        run_recipe(out, SIZES["ci"], steps=("own",), progress=False, overrides=["policy.loss.lambda_distill=0.003"])
    saved = (out / "recipe.json").read_text()
    with pytest.raises(ConfigError, match=r"recipe.json: .*overrides \(--set\) \['policy.loss.lambda_distill=0.003'\] -> \[\]"):
        run_recipe(out, SIZES["ci"], steps=("own",), progress=False)
    other = SIZES["ci"].model_copy(update={"stage2_steps": SIZES["ci"].stage2_steps + 1})
    with pytest.raises(ConfigError, match=r"size.stage2_steps"):
        run_recipe(out, other, steps=("own",), progress=False, overrides=["policy.loss.lambda_distill=0.003"])
    assert (out / "recipe.json").read_text() == saved
    # what only chooses what is evaluated may change
    curve = SIZES["ci"].model_copy(update={"eval_checkpoints": (1,), "video_fps": 10})
    with pytest.raises(RuntimeError, match="no stage-2 checkpoint"):
        run_recipe(out, curve, steps=("own",), progress=False, overrides=["policy.loss.lambda_distill=0.003"])
    assert json.loads((out / "recipe.json").read_text())["size"]["eval_checkpoints"] == [1]

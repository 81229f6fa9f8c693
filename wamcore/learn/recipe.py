"""``wamcore learn``: the CPU recipe, from nothing to a policy evaluated on held-out initial states.

Steps (each resumes: rerunning with the same ``--out`` continues where it stopped):

1. ``record``: scripted-policy demonstrations of the chosen libero_object tasks from *wide*
   placements (:mod:`wamcore.eval.placements`), never the evaluation's init states;
2. ``check``: no recorded placement coincides with an official init state of ``libero_object``
   or ``libero_object_swap`` (``heldout.json``; the recipe stops if one does);
3. ``stage1`` / ``stage2``: training at the ``cpu`` preset, frames decoded once into a cache;
4. ``eval``: closed loop with ``wamcore eval``'s harness on the ``learn`` eval spec (both suites,
   all 50 official init states of each task), checkpoint by checkpoint for success-vs-steps;
5. ``baseline``: open-loop replay of the demonstrations (nearest placement, and the first one),
   on the same keys, for ``wamcore compare`` (without cameras: replay reads no image, and
   rendering changes no simulated outcome);
6. ``own``: closed loop from the recording's own training placements (rung 2 of the ladder:
   can the policy reproduce what it was trained on?), the last checkpoint, into ``eval/own_<arm>``;
7. ``plot``: success against training steps (``success_vs_steps.png`` and ``.json``) from the
   evaluated checkpoints.

A size with a validation / test protocol (issue 39: ``val`` sets and a declared
``test_checkpoint``, ``cpu_roam``) runs instead: ``record``, ``record_clean`` (the same
placements without noise injection and without cameras, for the fair replay baseline), ``check`` (also: no recorded
placement holds a ``held_out`` slot map, no validation layout coincides with the recording or
the test keys), ``stage1``, ``stage2``, ``val`` (each validation set, checkpoint by checkpoint),
``test`` (the official init states, once, at ``test_checkpoint``, counted in
``test_ledger.json``), ``baseline`` (replays of the clean recording on test and val) and
``plot``. Its ``eval`` step is an error: the official init states are the test keys.

``--ablate-subgoal`` trains the same recipe with ``condition_on_subgoal: false`` into its own
folder (same seed, data and steps).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Literal, NamedTuple

from pydantic import Field, NonNegativeInt, PositiveInt, model_validator

from wamcore.errors import ConfigError
from wamcore.eval.goals import GoalSpec
from wamcore.eval.protocol import SlotMap, ValSplit, check_protocol_fields
from wamcore.io import atomic_write_json
from wamcore.specs import StrictModel

STEPS = ("record", "record_clean", "check", "stage1", "stage2", "eval", "val", "test", "own", "baseline", "plot")
#: what a run without ``--steps`` does: every step but ``own`` (rung 2 is asked for by name) and
#: the protocol's steps
DEFAULT_STEPS = ("record", "check", "stage1", "stage2", "eval", "baseline", "plot")
#: ... and for a size with a validation / test protocol (``record_clean`` where it injects noise)
PROTOCOL_STEPS = ("record", "record_clean", "check", "stage1", "stage2", "val", "test", "baseline", "plot")


def default_steps(size: "RecipeSize") -> tuple[str, ...]:
    if not size.has_protocol:
        return DEFAULT_STEPS
    return tuple(s for s in PROTOCOL_STEPS if s != "record_clean" or size.record_noise is not None)


class TaskLayout(StrictModel):
    """One task's own objects in a multi-task size (each libero_object scene has its own): the
    size's ``anchored``, ``shuffle`` and ``roam`` for that task's demonstrations and val sets."""

    anchored: tuple[str, ...]
    shuffle: tuple[str, ...] = ()
    roam: tuple[str, ...] = ()


class RecipeSize(StrictModel):
    """What the recipe records, trains and evaluates. ``SIZES["cpu"]``, the default, is the CPU
    recipe as it was run and measured (``results/learn/swap_layouts/record_noise``); the field
    defaults are the earlier wide-placement size (``results/learn/a40i``)."""

    tasks: tuple[int, ...] = (0,)
    demos_per_task: PositiveInt = 40
    placement_seed: int = Field(default=1000, ge=1000)
    #: objects that only jitter around their official spot (the rest roam the floor area)
    anchored: tuple[str, ...] = ("basket_1", "alphabet_soup_1")
    #: each object's yaw is its official one plus a draw from [-yaw_range, yaw_range] (radians;
    #: 0: every object keeps its official yaw)
    yaw_range: float = Field(default=0.5235987755982988, ge=0.0, le=3.141592653589793)
    #: how far an anchored object moves from its official spot, in x and y (metres)
    jitter: float = Field(default=0.05, ge=0.0)
    #: anchored objects that trade official slots under a random permutation (the target then
    #: roams over the scene's slots), in a share ``shuffle_fraction`` of the demonstrations
    shuffle: tuple[str, ...] = ()
    shuffle_fraction: float = Field(default=1.0, ge=0.0, le=1.0)
    #: every shuffled demonstration moves each object of ``shuffle`` off its own slot (with two
    #: objects: they trade), so ``shuffle_fraction`` is the share in the changed layout
    shuffle_derange: bool = False
    #: anchored objects that leave their slot in a share ``roam_fraction`` of the demonstrations
    #: for a uniform position over the floor area (never within ``slot_radius`` of a held-out slot)
    roam: tuple[str, ...] = ()
    roam_fraction: float = Field(default=0.5, ge=0.0, le=1.0)
    #: the arm's start: 0 keeps official state 0's pose in every demonstration; else nominal
    #: joints plus Gaussian noise of this spread (radians; robosuite's own is 0.02)
    robot_joint_noise: float = Field(default=0.0, ge=0.0, le=0.2)
    #: noise injection while recording (recovery data): Gaussian spread added to every executed
    #: action, per dimension; the recorded action stays the scripted policy's clean one (None: off)
    record_noise: tuple[float, ...] | None = None
    #: actions the scripted policy's chunk runs before it replans while recording (None: the eval
    #: spec's 8); 1 labels every noisy state with the scripted policy's answer to that state
    record_actions_per_chunk: PositiveInt | None = None
    image_size: PositiveInt = 64
    render_size: PositiveInt = 128
    #: how recorded frames are stored: "image" is lossless (training sees what evaluation feeds)
    camera_dtype: Literal["video", "image"] = "image"
    delta: PositiveInt = 8
    val_episodes: int = 2
    stage1_steps: PositiveInt = 800
    stage1_batch: PositiveInt = 32
    stage2_steps: PositiveInt = 3000
    stage2_batch: PositiveInt = 16
    lr: float = 5e-4
    warmup_steps: int = 200
    #: stage 2's learning rate after warmup: held ("constant") or decayed to zero ("cosine");
    #: stage 1 always decays
    stage2_schedule: Literal["cosine", "constant"] = "cosine"
    checkpoint_every: PositiveInt = 1000
    keep_checkpoints: PositiveInt = 6
    #: DataLoader workers: from the frame cache a sample costs ~0.2 ms against ~1 s of model per
    #: step, so on 2 cores a worker process only competes with the model
    num_workers: int = 0
    sim_workers: PositiveInt = 2
    seed: int = 0
    eval_checkpoints: tuple[int, ...] = ()  # steps to evaluate besides the last (success vs steps)
    #: init states per task for the checkpoints of ``eval_checkpoints`` (the first ones of the
    #: official 50; the last checkpoint always gets all of them); None: all
    curve_trials: PositiveInt | None = 10
    #: frame rate of the last checkpoint's episode videos (a divisor of 20): only those frames render
    video_fps: PositiveInt = 5
    #: overrides of the cpu policy preset (sections merge), e.g. {"expert": {"layers": 6}}
    policy: dict[str, Any] = Field(default_factory=dict)
    #: the blind replays the baseline step evaluates on the test keys: ``nearest`` (the recorded
    #: demonstration from the placement nearest the episode's, the fair memorisation baseline) and
    #: ``first`` (always the first demonstration); validation sets get ``nearest`` only
    baseline_replays: tuple[Literal["nearest", "first"], ...] = Field(default=("nearest", "first"), min_length=1)
    #: stage 2 draws the samples at an episode's first ``stage2_start_frames`` frames
    #: ``stage2_start_weight`` times as often as the rest (``stage2.sampling``; 0: uniform)
    stage2_start_frames: int = Field(default=0, ge=0)
    stage2_start_weight: PositiveInt = 1
    #: ... counting from each change of the gripper command too (``stage2.sampling.at_gripper_changes``)
    stage2_start_at_gripper_changes: bool = False
    #: stage 2's EMA of the weights (``stage2.ema.decay``; None: off), which evaluation then uses
    ema_decay: float | None = Field(default=None, gt=0.0, lt=1.0)
    # ---- the validation / test protocol (issue 39; wamcore.eval.protocol, docs/protocol.md)
    #: slot maps no demonstration holds (the sampler redraws them, the check step proves it),
    #: each naming the split that measures it
    held_out: tuple[SlotMap, ...] = ()
    #: task -> its own objects (a ten-task size); a task not named uses ``anchored``, ``shuffle``
    #: and ``roam``. Its held-out maps are the ``held_out`` entries with that ``task``
    task_layouts: dict[int, TaskLayout] = Field(default_factory=dict)
    #: an object within this distance (x-y, metres) of a slot's official spot is at that slot
    slot_radius: float = Field(default=0.05, gt=0.0)
    #: validation sets: fresh placements under seeds of their own, where every choice is made
    val: tuple[ValSplit, ...] = ()
    #: the stage-2 step the ``test`` step evaluates on the official init states, declared before
    #: training (it is pinned in recipe.json like every trained field); None: no test step
    test_checkpoint: PositiveInt | None = None
    #: which full draw this is: the recording's placement seed and the training seed both move
    #: by it (draw 0 is the size as declared)
    draw: NonNegativeInt = 0
    #: demonstrations whose goal and instruction name another object of the scene (issue 40,
    #: wamcore.eval.goals; libero_object_task's pairs never drawn); None: every one the task's own
    goals: GoalSpec | None = None

    @property
    def has_protocol(self) -> bool:
        return bool(self.val) or self.test_checkpoint is not None

    @property
    def recording_seed(self) -> int:
        return self.placement_seed + self.draw

    def layout(self, task: int) -> TaskLayout:
        """The objects of ``task``'s demonstrations: its ``task_layouts`` entry or the shared fields."""
        return self.task_layouts.get(int(task)) or TaskLayout(anchored=self.anchored, shuffle=self.shuffle,
                                                              roam=self.roam)

    def maps(self, task: int) -> list[SlotMap]:
        """The held-out maps of ``task`` (those naming it, and those for every task)."""
        return [m for m in self.held_out if m.applies_to(task)]

    @property
    def per_task(self) -> bool:
        """Whether tasks differ in their objects or maps (the placements then carry ``per_task``)."""
        return bool(self.task_layouts) or any(m.task is not None for m in self.held_out)

    @model_validator(mode="after")
    def _protocol(self) -> "RecipeSize":
        from wamcore.eval.placements import check_slot_map, contains_slots

        check_protocol_fields(self.held_out, self.val, self.recording_seed)
        unknown = sorted(set(self.task_layouts) - set(self.tasks))
        if unknown:
            raise ValueError(f"task_layouts: tasks {unknown} are not in tasks {list(self.tasks)}")
        for i, m in enumerate(self.held_out):
            if m.task is not None and m.task not in self.tasks:
                raise ValueError(f"held_out[{i}].task: {m.task} is not in tasks {list(self.tasks)}")
        for t in self.tasks:
            lay, where = self.layout(t), (f"task_layouts[{t}]." if t in self.task_layouts else "")
            loose = sorted(set(lay.roam) - set(lay.anchored))
            if loose:
                raise ValueError(f"{where}roam: {loose} are not in anchored {list(lay.anchored)}; only an anchored "
                                 "object has a slot to leave (the others roam in every demonstration)")
            identity = {n: n for n in lay.shuffle}
            for i, m in enumerate(self.held_out):
                if not m.applies_to(t):
                    continue
                field = f"held_out[{i}].slots" + (f" (task {t})" if self.per_task else "")
                check_slot_map(m.slots, lay.shuffle, field)
                if self.shuffle_fraction < 1.0 and contains_slots(identity, m.slots):
                    raise ValueError(f"{field}: {m.slots} is the official layout's; every demonstration that "
                                     f"keeps its slots (shuffle_fraction {self.shuffle_fraction}) would record it")
            for i, v in enumerate(self.val):
                if v.layouts == "held_out" and not any(m.measured_by == "val" for m in self.maps(t)):
                    raise ValueError(f"val[{i}].layouts: 'held_out' needs a held_out map with measured_by 'val' for "
                                     f"task {t}")
        if (self.val or self.held_out) and self.test_checkpoint is None:
            raise ValueError("test_checkpoint: a size with val sets or held_out maps declares the checkpoint its test "
                             "step evaluates, before training")
        if self.test_checkpoint is not None:
            every, total, keep = self.checkpoint_every, self.stage2_steps, self.keep_checkpoints
            first_kept = total - (keep - 1) * every
            if self.test_checkpoint % every or self.test_checkpoint > total or self.test_checkpoint < first_kept:
                raise ValueError(f"test_checkpoint: {self.test_checkpoint} is not a kept stage-2 checkpoint (multiples "
                                 f"of checkpoint_every={every} from {max(every, first_kept)} to stage2_steps={total}, "
                                 f"keep_checkpoints={keep})")
        return self


#: every object within +-3 cm of its official state-0 spot at its official yaw: official-style
#: layouts, none within 1 cm (every object) of an official init state (the recipe's check step)
OFFICIAL_STYLE = ("alphabet_soup_1", "basket_1", "butter_1", "cream_cheese_1", "milk_1", "salad_dressing_1",
                  "tomato_sauce_1")


_CPU_POLICY = {"expert_views": ["wrist"], "loss": {"lambda_distill": 0.003},
               "expert": {"sample_temperature": 0.0, "chunk_ensemble": 0.5}}

#: the graspable objects of libero_object task 0's scene (the basket is the container)
GRASPABLE = ("alphabet_soup_1", "butter_1", "cream_cheese_1", "milk_1", "salad_dressing_1", "tomato_sauce_1")


class ObjectScene(NamedTuple):
    """One libero_object scene (official state 0): its target, the distractor whose slot
    libero_object_swap puts the target at, the val set's held-out slot, and its graspable objects."""

    target: str
    swap_slot: str
    val_slot: str
    graspable: tuple[str, ...]


#: libero_object's ten scenes. swap_slot is measured (docs/protocol.md, "Toward ten tasks"); the
#: val slot is the other distractor whose official spot is nearest the centre of the scene's
#: graspable objects (in task 0 the salad dressing, cpu_roam's val_heldout); each scene's basket is
#: the container. tests/learn/test_protocol_sim.py checks the table against the simulator
OBJECT_SCENES = {
    0: ObjectScene("alphabet_soup_1", "butter_1", "salad_dressing_1",
                  ("alphabet_soup_1", "butter_1", "cream_cheese_1",
                   "milk_1", "salad_dressing_1", "tomato_sauce_1")),
    1: ObjectScene("cream_cheese_1", "alphabet_soup_1", "tomato_sauce_1",
                  ("alphabet_soup_1", "butter_1", "cream_cheese_1",
                   "milk_1", "orange_juice_1", "tomato_sauce_1")),
    2: ObjectScene("salad_dressing_1", "tomato_sauce_1", "cream_cheese_1",
                  ("alphabet_soup_1", "cream_cheese_1", "ketchup_1",
                   "milk_1", "salad_dressing_1", "tomato_sauce_1")),
    3: ObjectScene("bbq_sauce_1", "chocolate_pudding_1", "cream_cheese_1",
                  ("alphabet_soup_1", "bbq_sauce_1", "chocolate_pudding_1",
                   "cream_cheese_1", "ketchup_1", "salad_dressing_1")),
    4: ObjectScene("ketchup_1", "cream_cheese_1", "bbq_sauce_1",
                  ("alphabet_soup_1", "bbq_sauce_1", "cream_cheese_1",
                   "ketchup_1", "milk_1", "salad_dressing_1")),
    5: ObjectScene("tomato_sauce_1", "milk_1", "bbq_sauce_1",
                  ("bbq_sauce_1", "butter_1", "chocolate_pudding_1",
                   "milk_1", "orange_juice_1", "tomato_sauce_1")),
    6: ObjectScene("butter_1", "tomato_sauce_1", "chocolate_pudding_1",
                  ("bbq_sauce_1", "butter_1", "chocolate_pudding_1",
                   "ketchup_1", "orange_juice_1", "tomato_sauce_1")),
    7: ObjectScene("milk_1", "cream_cheese_1", "butter_1",
                  ("butter_1", "chocolate_pudding_1", "cream_cheese_1",
                   "milk_1", "orange_juice_1", "tomato_sauce_1")),
    8: ObjectScene("chocolate_pudding_1", "ketchup_1", "orange_juice_1",
                  ("alphabet_soup_1", "bbq_sauce_1", "chocolate_pudding_1",
                   "ketchup_1", "orange_juice_1", "salad_dressing_1")),
    9: ObjectScene("orange_juice_1", "chocolate_pudding_1", "bbq_sauce_1",
                  ("bbq_sauce_1", "butter_1", "chocolate_pudding_1",
                   "ketchup_1", "orange_juice_1", "salad_dressing_1")),
}


def objects10_layouts() -> tuple[dict[int, TaskLayout], tuple[SlotMap, ...]]:
    """The ten-task size's per-task objects (every object anchored, the graspable ones trading
    slots) and its held-out maps (per task: the target at swap's slot, test; at the val slot, val)."""
    layouts = {t: TaskLayout(anchored=("basket_1", *s.graspable), shuffle=s.graspable)
               for t, s in OBJECT_SCENES.items()}
    maps = tuple(m for t, s in OBJECT_SCENES.items() for m in (
        SlotMap(name="swap", slots={s.target: s.swap_slot}, measured_by="test", task=t),
        SlotMap(name="target_at_val_slot", slots={s.target: s.val_slot}, measured_by="val", task=t)))
    return layouts, maps

SIZES = {
    # issue 39's protocol (results/learn/roam/draw0: draw 0 on val, 1/20 and 0/20; no test yet):
    # the six graspable objects trade official slots (each
    # jittered by up to 3 cm) in 3 of 4 demonstrations; the soup never at the butter's slot
    # (libero_object_swap's layout, measured by test) nor at the salad dressing's (measured by
    # val_heldout); the cpu size's recording and training levers otherwise
    "cpu_roam": RecipeSize(demos_per_task=80, placement_seed=3000, anchored=OFFICIAL_STYLE, yaw_range=0.0, jitter=0.03,
                           shuffle=GRASPABLE, shuffle_fraction=0.75, robot_joint_noise=0.02,
                           record_noise=(0.3, 0.3, 0.3, 0.1, 0.1, 0.1, 0.0), record_actions_per_chunk=1,
                           stage2_steps=4000, checkpoint_every=500, stage2_schedule="constant",
                           eval_checkpoints=(2000,), ema_decay=0.999, stage2_start_frames=24, stage2_start_weight=4,
                           policy=_CPU_POLICY,
                           # the fair baseline only: the first demonstration's replay took 100 of
                           # draw 0's 240 baseline episodes (about 23 of its 56 minutes)
                           baseline_replays=("nearest",),
                           held_out=(SlotMap(name="swap", slots={"alphabet_soup_1": "butter_1"}, measured_by="test"),
                                     SlotMap(name="soup_at_salad_dressing",
                                             slots={"alphabet_soup_1": "salad_dressing_1"}, measured_by="val")),
                           val=(ValSplit(name="val_train", seed=5000, trials=20, layouts="train"),
                                ValSplit(name="val_heldout", seed=5001, trials=20, layouts="held_out")),
                           test_checkpoint=4000),
    # results/learn/swap_layouts/record_noise: 80 official-style demonstrations, the soup and the
    # butter trading slots in half of them, recorded with noise injection (clean labels); the
    # first frames drawn 4x as often in stage 2. 76 minutes on 2 cores, all steps together
    "cpu": RecipeSize(demos_per_task=80, anchored=OFFICIAL_STYLE, yaw_range=0.0, jitter=0.03,
                      shuffle=("alphabet_soup_1", "butter_1"), shuffle_fraction=0.5, shuffle_derange=True,
                      robot_joint_noise=0.02, record_noise=(0.3, 0.3, 0.3, 0.1, 0.1, 0.1, 0.0),
                      record_actions_per_chunk=1, stage2_steps=4000, checkpoint_every=500,
                      stage2_schedule="constant", eval_checkpoints=(2000,), ema_decay=0.999,
                      stage2_start_frames=24, stage2_start_weight=4, policy=_CPU_POLICY),
    # results/learn/final_official_style/constant_lr: the target anchored at its official slot,
    # 40 clean demonstrations; 49 minutes on 2 cores, all steps together
    "cpu_official_style": RecipeSize(anchored=OFFICIAL_STYLE, yaw_range=0.0, jitter=0.03, checkpoint_every=500,
                                     stage2_schedule="constant", eval_checkpoints=(1500,), ema_decay=0.999,
                                     policy=_CPU_POLICY),
    # issue 40's ten-task size (not run yet): cpu_roam's protocol in each of libero_object's ten
    # scenes, with each scene's own objects and held-out maps (OBJECT_SCENES), goal-object
    # demonstrations, and the levers the
    # val lever table carries (visual standardisation, 6,000 steps, no chunk blending). 400
    # demonstrations: about 2 h 50 min of recording at draw 0's 25 s each, over several sittings
    "cpu_objects10": RecipeSize(tasks=tuple(range(10)), demos_per_task=40, placement_seed=4000,
                                anchored=("basket_1",), yaw_range=0.0, jitter=0.03,
                                task_layouts=objects10_layouts()[0], held_out=objects10_layouts()[1],
                                shuffle_fraction=0.75, robot_joint_noise=0.02,
                                record_noise=(0.3, 0.3, 0.3, 0.1, 0.1, 0.1, 0.0), record_actions_per_chunk=1,
                                stage2_steps=6000, checkpoint_every=500, stage2_schedule="constant",
                                ema_decay=0.999, stage2_start_frames=24, stage2_start_weight=4,
                                # instruction dropout 0.1 so language guidance (expert.guidance_scale)
                                # can be measured at load time
                                policy={**_CPU_POLICY, "loss": {"lambda_distill": 0.003, "instruction_dropout": 0.1},
                                        "expert": {"sample_temperature": 0.0, "chunk_ensemble": 0.0,
                                                   "visual_standardize": True}},
                                baseline_replays=("nearest",),
                                # a quarter of the demonstrations name another object of the scene
                                # (libero_object_task's pairs never): the instruction decides
                                goals=GoalSpec(fraction=0.25),
                                val=(ValSplit(name="val_train", seed=5100, trials=10, layouts="train"),
                                     ValSplit(name="val_heldout", seed=5101, trials=10, layouts="held_out")),
                                test_checkpoint=6000),
    # every step at the smallest size (tests, a smoke run)
    "ci": RecipeSize(demos_per_task=2, stage1_steps=4, stage1_batch=4, stage2_steps=4, stage2_batch=2,
                     val_episodes=0, checkpoint_every=2, warmup_steps=0, num_workers=0),
}

#: the committed result each named size was measured in (results/learn/...), None where no run
#: of it is committed yet (tests check both: a measured size gives its result's run config)
MEASURED = {"cpu": "swap_layouts/record_noise", "cpu_official_style": "final_official_style/constant_lr",
            "cpu_roam": "roam/draw0", "cpu_objects10": None, "ci": None}
#: the size the results index compares every run with
DEFAULT_SIZE = "cpu"


def record_spec(size: RecipeSize):
    from wamcore.eval.placements import PlacementSpec
    from wamcore.eval.spec import EvalSpec, SuiteSpec, upstream_max_steps

    extra = {} if size.record_actions_per_chunk is None else {"actions_per_chunk": size.record_actions_per_chunk}
    return EvalSpec(suites=(SuiteSpec(name="libero_object", tasks=size.tasks,
                                      max_steps=upstream_max_steps("libero_object")),),
                    trials_per_task=size.demos_per_task, render_size=size.render_size, **extra,
                    goals=size.goals,
                    policy_image_size=size.image_size, hard_reset=False,
                    placements=PlacementSpec(seed=size.recording_seed, anchored=size.anchored,
                                             yaw_range=size.yaw_range, jitter=size.jitter,
                                             shuffle=size.shuffle, shuffle_fraction=size.shuffle_fraction,
                                             shuffle_derange=size.shuffle_derange,
                                             roam=size.roam, roam_fraction=size.roam_fraction,
                                             robot_joint_noise=size.robot_joint_noise,
                                             exclude=tuple(m.slots for m in size.held_out if m.task is None),
                                             per_task=_per_task(size, lambda t: {"exclude": [m.slots for m in
                                                                                             size.maps(t)]}),
                                             **({"slot_radius": size.slot_radius} if size.held_out else {})))


def _per_task(size: RecipeSize, maps) -> dict[int, dict[str, Any]]:
    """The placements' ``per_task`` of a size whose tasks differ: each task's objects and ``maps(task)``."""
    if not size.per_task:
        return {}
    return {t: {**size.layout(t).model_dump(mode="json"), **maps(t)} for t in size.tasks}


def val_spec(size: RecipeSize, split: ValSplit):
    """A validation set's keys: ``split.trials`` fresh placements per task under its own seed, from
    the recording's distribution (``train``) or at the ``val`` held-out maps (``held_out``), with
    the evaluation's chunking and cameras."""
    from wamcore.eval.spec import EvalSpec

    rec = record_spec(size)
    placements = rec.placements.model_dump(mode="json") | {"seed": split.seed}
    if split.layouts == "held_out":
        # the target stays at its held-out slot: no trial roams
        def held(maps):
            return {"roam": [], "require": [m.slots for m in maps if m.measured_by == "val"],
                    "exclude": [m.slots for m in maps if m.measured_by != "val"]}

        placements |= {"shuffle_fraction": 1.0, "slot_radius": size.slot_radius,
                       **held([m for m in size.held_out if m.task is None])}
        if size.per_task:
            placements["per_task"] = _per_task(size, lambda t: held(size.maps(t)))
    spec = {**rec.model_dump(mode="json"), "trials_per_task": split.trials, "render_cameras": True,
            "actions_per_chunk": eval_spec(size).actions_per_chunk, "placements": placements, "split": split.name}
    if split.layouts == "held_out":
        spec.pop("goals", None)  # every trial's goal is the target its held-out slot names
    return EvalSpec.model_validate(spec)


def test_spec(size: RecipeSize):
    """The test keys: the official init states of the evaluation suites (the ``learn`` keys)."""
    from wamcore.eval.spec import EvalSpec

    return EvalSpec.model_validate({**eval_spec(size).model_dump(mode="json"), "split": "test"})


test_spec.__test__ = False  # not a pytest test when imported into a test module


def split_spec(size: RecipeSize, split: str):
    """The eval spec of a named split of a size: ``test``, a ``val`` set's name or ``record`` (the
    recording's placements), for ``wamcore eval --spec`` on any policy or export."""
    names = ["test", *(v.name for v in size.val), "record"]
    if split == "test":
        return test_spec(size)
    if split == "record":
        return record_spec(size)
    for v in size.val:
        if v.name == split:
            return val_spec(size, v)
    raise ValueError(f"--split {split!r}: this size's splits are {names}")


def own_spec(size: RecipeSize):
    """The recording's spec with cameras on, over its training placements (trial k = demonstration
    k; the held-out last ``val_episodes`` are left out): rung 2 of the ladder. One task only."""
    if len(size.tasks) != 1:
        raise ValueError(f"tasks={list(size.tasks)}: the own-placements step evaluates one task")
    trials = size.demos_per_task - size.val_episodes
    if trials < 1:
        raise ValueError(f"demos_per_task={size.demos_per_task} with val_episodes={size.val_episodes} "
                         "leaves no training placement to evaluate")
    return record_spec(size).model_copy(update={"trials_per_task": trials, "render_cameras": True,
                                                "actions_per_chunk": eval_spec(size).actions_per_chunk})


def eval_spec(size: RecipeSize):
    from wamcore.eval.spec import EvalSpec, SuiteSpec, learn_spec

    spec = learn_spec(policy_image_size=size.image_size, render_size=size.render_size)
    if size.tasks == (0,):
        return spec
    return EvalSpec.model_validate({**spec.model_dump(mode="json"), "suites": [
        SuiteSpec(name=s.name, tasks=size.tasks, max_steps=s.max_steps).model_dump() for s in spec.suites]})


def arm_tag(ablate_subgoal: bool = False, family: str | None = None, frozen_world: bool = False) -> str:
    """The name of an arm's stage-2 folder (``train_<tag>``, ``train`` for the main arm) and of its
    evaluations (``eval/.../<tag>``): ``subgoal`` (the main arm), ``no_subgoal`` (the ablation),
    ``<family>`` (another backbone family on the same recording and stage 1, its D trained as the
    main arm's) or ``<family>_frozen_world`` (its D and teacher the main arm's, frozen: level 3)."""
    if family is None:
        if frozen_world:
            raise ValueError("frozen_world: the main arm trains its own world decoder; a frozen one is for "
                             "another family (--family)")
        return "no_subgoal" if ablate_subgoal else "subgoal"
    if ablate_subgoal:
        raise ValueError("--ablate-subgoal with --family: the ablation is an arm of the main family only")
    return f"{family}_frozen_world" if frozen_world else family


def run_config(out: Path, size: RecipeSize, backbone: str = "qwen3vl", ablate_subgoal: bool = False,
               overrides: list[str] | None = None, family: str | None = None, frozen_world: bool = False):
    """The recipe's run config; ``overrides`` are ``--set KEY=VALUE`` items of the run config.
    ``family``: another backbone family's arm (:func:`arm_tag`); ``frozen_world``: its stage 2
    loads the main arm's world model (teacher and D at ``size.test_checkpoint``), frozen."""
    from wamcore.policy.presets import cpu_policy_config
    from wamcore.train.config import with_overrides

    tag = arm_tag(ablate_subgoal, family, frozen_world)
    if family == backbone:
        raise ValueError(f"--family {family}: that is the run's own family (--backbone); name another one")
    arm_family = family or backbone
    name = f"learn-{arm_family}" + ("-no-subgoal" if ablate_subgoal else "") + ("-frozen-world" if frozen_world else "")
    policy = cpu_policy_config(arm_family, **{**size.policy, "name": name,
                                              "condition_on_subgoal": not ablate_subgoal})
    if frozen_world:  # D cannot move: the freeze spec closes its group before step 1
        policy = policy.model_copy(update={"freeze": policy.freeze.model_copy(
            update={"groups": {**policy.freeze.groups, "decoder": "frozen"}})})
    train_dir = out / ("train" if tag == "subgoal" else f"train_{tag}")
    lr = size.lr
    common = {"log_every": 10, "checkpoint_every": size.checkpoint_every, "keep_checkpoints": size.keep_checkpoints,
              "seed": size.seed + size.draw, "device": "cpu"}
    optim = {"warmup_steps": size.warmup_steps, "schedule": "cosine"}
    return with_overrides({
        "policy": policy.model_dump(mode="json"),
        "data": {"dataset": str(out / "dataset"), "delta": size.delta, "val_episodes": size.val_episodes,
                 "num_workers": size.num_workers, "frame_cache": str(out / "frame_cache"),
                 "feature_cache": str(out / "feature_cache")},
        "stage1": {**common, "steps": size.stage1_steps, "batch_size": size.stage1_batch,
                   "output_dir": str(out / "train" / "stage1"), "optim": {**optim, "lr_world": 1e-3}},
        "stage2": {**common, "steps": size.stage2_steps, "batch_size": size.stage2_batch,
                   "output_dir": str(train_dir / "stage2"),
                   "optim": {**optim, "schedule": size.stage2_schedule,
                             "lr_backbone": lr, "lr_expert": lr, "lr_world": lr, "lr_mapper": lr},
                   **_world_source(out, size, frozen_world),
                   "sampling": {"start_frames": size.stage2_start_frames, "start_weight": size.stage2_start_weight,
                                "at_gripper_changes": size.stage2_start_at_gripper_changes},
                   **({"ema": {"decay": size.ema_decay}} if size.ema_decay is not None else {})},
    }, overrides)


def _world_source(out: Path, size: RecipeSize, frozen_world: bool) -> dict[str, Any]:
    """Where stage 2's world model comes from: stage 1 (trained on in stage 2), or, frozen, the
    main arm's stage-2 checkpoint at ``size.test_checkpoint`` with its digest (level 3)."""
    if not frozen_world:
        return {"init_from": str(out / "train" / "stage1" / "checkpoints" / f"step-{size.stage1_steps:08d}")}
    from wamcore.train.checkpoint import open_checkpoint
    from wamcore.train.stages import world_digest

    step = size.test_checkpoint or size.stage2_steps
    source = out / "train" / "stage2" / "checkpoints" / f"step-{step:08d}"
    if not source.is_dir():
        raise ValueError(f"--frozen-world: {source} is missing; train the main arm's stage 2 to step {step} "
                         "(size.test_checkpoint) first")
    # the trained weights, as stage2.world_from loads them (load_frozen_world)
    return {"init_from": None, "world_from": {"checkpoint": str(source),
                                              "digest": world_digest(open_checkpoint(source).weights())}}


def load_size(ref: str) -> RecipeSize:
    """A named size (``cpu``, ``ci``) or a JSON/YAML file of :class:`RecipeSize` fields."""
    if ref in SIZES:
        return SIZES[ref]
    from wamcore.policy.config import ConfigError, read_config_file

    if not Path(ref).is_file():
        raise ValueError(f"--size {ref!r}: expected one of {sorted(SIZES)} or a JSON/YAML file of recipe fields")
    try:
        return RecipeSize.model_validate(read_config_file(ref))
    except ConfigError:
        raise
    except ValueError as exc:
        raise ValueError(f"{ref}: invalid recipe size: {exc}") from exc


def with_draw(size: RecipeSize, draw: int) -> RecipeSize:
    """Full draw ``draw`` of a size (validated: a draw whose recording seed is a val seed is an error)."""
    try:
        return RecipeSize.model_validate({**size.model_dump(mode="json"), "draw": draw})
    except ValueError as exc:
        errors = getattr(exc, "errors", None)
        why = "; ".join(e["msg"].removeprefix("Value error, ") for e in errors()) if callable(errors) else str(exc)
        raise ValueError(f"--draw {draw}: {why}") from exc


#: size fields a later call may change: they choose what is evaluated, not what is recorded or trained
EVAL_ONLY_SIZE_FIELDS = frozenset({"eval_checkpoints", "curve_trials", "video_fps", "sim_workers", "num_workers",
                                   "baseline_replays"})


def protocol_baseline_runs(size: RecipeSize) -> list[tuple[str, str, Any]]:
    """The blind replays of a protocol size's baseline step: (results folder under eval/, replay
    mode, eval spec): each of ``baseline_replays`` on the test keys, the nearest on every val set."""
    suffix = "_clean" if size.record_noise is not None else ""
    runs = [(f"test/replay_{m}{suffix}", m, test_spec(size)) for m in size.baseline_replays]
    return runs + [(f"val/{v.name}/replay_nearest{suffix}", "nearest", val_spec(size, v)) for v in size.val]


def check_same_recipe(path: Path, recipe: dict[str, Any]) -> None:
    """A later call on an existing run must name the same backbone, ``--set`` overrides and size
    (apart from :data:`EVAL_ONLY_SIZE_FIELDS`): recipe.json is the record of what made the run's
    results, so a call that would change it is an error naming what differs."""
    if not path.is_file():
        return
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ConfigError(f"{path}: unreadable ({e}); it records how this run was made") from e
    diff = []
    if saved.get("backbone") != recipe["backbone"]:
        diff.append(f"backbone {saved.get('backbone')!r} -> {recipe['backbone']!r}")
    if list(saved.get("overrides") or []) != recipe["overrides"]:
        diff.append(f"overrides (--set) {list(saved.get('overrides') or [])} -> {recipe['overrides']}")
    old_size = saved.get("size") or {}
    for k in sorted(set(old_size) | set(recipe["size"])):
        if k not in EVAL_ONLY_SIZE_FIELDS and k in old_size and old_size[k] != recipe["size"].get(k):
            diff.append(f"size.{k} {old_size[k]!r} -> {recipe['size'].get(k)!r}")
    if diff:
        raise ConfigError(f"{path}: this run was made with other settings than this call's: {'; '.join(diff)}. "
                          "Pass the same --size, --backbone and --set as recipe.json (or use a new --out)")


def run_recipe(out: str | Path, size: str | RecipeSize = "cpu", *, backbone: str = "qwen3vl",
               steps: tuple[str, ...] | None = None, ablate_subgoal: bool = False, mujoco_gl: str = "egl",
               progress: bool = True, stage2_stop_at: int | None = None,
               overrides: list[str] | None = None, allow_test_reuse: bool = False, family: str | None = None,
               frozen_world: bool = False) -> dict[str, Any]:
    """Run the named recipe steps in order (each resumes); returns what each step reported.

    ``stage2_stop_at``: end stage 2 at that step (a checkpoint step) with the full run's config
    and schedule, so the run is the same run's prefix (an ablation compared at a checkpoint);
    a later call without it goes on to the end. ``overrides``: ``--set KEY=VALUE`` items of the
    run config (``stage2.optim.lr_expert=1e-4``, ``policy.expert.layers=6``), merged before any
    step runs; the merged config is what training saves. ``steps`` None: :func:`default_steps`.
    ``allow_test_reuse``: the ``test`` step may evaluate past the ledger's limit (it is counted).
    ``family`` / ``frozen_world``: another backbone family's arm on this run's recording and stage
    1 (:func:`arm_tag`); its steps are stage2, val, test and plot (default: those)."""
    from wamcore.eval.record import RecordOptions, record_dataset
    from wamcore.eval.runner import run_eval
    from wamcore.scripted import make_scripted_policy
    from wamcore.train.loop import checkpoints, train
    from wamcore.train.stages import Stage1Runner, Stage2Runner

    cfg = load_size(size) if isinstance(size, str) else size
    if family is not None and steps is None:
        steps = ("stage2", "val", "test", "plot") if cfg.has_protocol else ("stage2", "eval", "plot")
    steps = default_steps(cfg) if steps is None else tuple(steps)
    shared = [s for s in steps if s in ("record", "record_clean", "check", "stage1", "baseline", "own")]
    if family is not None and shared:
        raise ValueError(f"steps: {shared} belong to the run itself (its recording, stage 1 and baselines), not to "
                         f"the {family} arm; run them without --family first")
    unknown = [s for s in steps if s not in STEPS]
    if unknown:
        raise ValueError(f"steps: unknown {unknown}; choose from {list(STEPS)}")
    if cfg.has_protocol and "eval" in steps:
        raise ValueError("steps: eval evaluates the official init states, which are this size's test keys; with a "
                         "protocol (size.val, size.test_checkpoint) choices are made by the val step and test is "
                         "evaluated once by the test step")
    protocol_only = [s for s in steps if s in ("val", "test", "record_clean") and not cfg.has_protocol]
    if protocol_only:
        raise ValueError(f"steps: {protocol_only} need a size with a protocol (size.val and size.test_checkpoint; "
                         "--size cpu_roam)")
    out = Path(out)
    tag = arm_tag(ablate_subgoal, family, frozen_world)
    run = run_config(out, cfg, backbone, ablate_subgoal, overrides, family, frozen_world)  # a bad --set fails first
    record_spec(cfg)  # and so does a bad placement field (shuffle naming an object not anchored, say)
    out.mkdir(parents=True, exist_ok=True)
    recipe = {"size": cfg.model_dump(mode="json"), "backbone": backbone, "overrides": list(overrides or [])}
    check_same_recipe(out / "recipe.json", recipe)
    atomic_write_json(out / "recipe.json", recipe)
    report: dict[str, Any] = {}
    timings_path = out / "timings.json"
    timings = json.loads(timings_path.read_text()) if timings_path.is_file() else {}

    def timed(name: str, fn):
        t = time.perf_counter()
        result = fn()
        timings[name] = round(timings.get(name, 0.0) + time.perf_counter() - t, 1)
        atomic_write_json(timings_path, timings)
        report[name] = result
        return result

    if "record" in steps:
        timed("record", lambda: {k: v for k, v in record_dataset(
            make_scripted_policy(), record_spec(cfg), out / "dataset", workers=cfg.sim_workers,
            options=RecordOptions(camera_dtype=cfg.camera_dtype, action_noise=cfg.record_noise),
            progress=progress, mujoco_gl=mujoco_gl).items() if k != "eval"})
    if "record_clean" in steps:  # the fair memorisation baseline's recording: the same placements, no noise;
        # blind (actions, states, placements), as the replay that reads it is
        timed("record_clean", lambda: {k: v for k, v in record_dataset(
            make_scripted_policy(), record_spec(cfg).model_copy(update={"render_cameras": False}),
            out / "dataset_clean", workers=cfg.sim_workers,
            options=RecordOptions(camera_dtype=cfg.camera_dtype, cameras=False), progress=progress,
            mujoco_gl=mujoco_gl).items() if k != "eval"})
    if "check" in steps:
        from wamcore.eval.heldout import check_heldout

        def check():
            verdict = check_heldout(out / "dataset", mujoco_gl=mujoco_gl)
            if cfg.has_protocol:
                from wamcore.eval.protocol import check_splits

                verdict["protocol"] = check_splits(out / "dataset", cfg.held_out,
                                                   {v.name: val_spec(cfg, v) for v in cfg.val}, cfg.slot_radius,
                                                   mujoco_gl=mujoco_gl)
                verdict["ok"] = verdict["ok"] and verdict["protocol"]["ok"]
            return verdict

        verdict = timed("check", check)
        atomic_write_json(out / "heldout.json", verdict)
        if verdict["coincidences"]:
            raise RuntimeError(f"{out / 'heldout.json'}: recorded placements coincide with evaluation init states: "
                               f"{verdict['coincidences'][:5]}")
        if verdict["held_out_goal_pairs"]:
            raise RuntimeError(f"{out / 'heldout.json'}: recorded episodes name held-out (scene, object) pairs of "
                               f"libero_object_task (goals.held_out): {verdict['held_out_goal_pairs'][:5]}")
        if not verdict["ok"]:
            raise RuntimeError(f"{out / 'heldout.json'}: the recording breaks the protocol (size.held_out, size.val): "
                               f"{verdict['protocol']['problems'][:5]}")
    if "stage1" in steps:
        timed("stage1", lambda: train(run, Stage1Runner(), progress=progress).last_metrics)
    if "stage2" in steps:
        def stage2():
            stop = None
            if stage2_stop_at is not None:
                every, total = run.stage2.checkpoint_every, run.stage2.steps
                if stage2_stop_at % every or not 0 < stage2_stop_at <= total:
                    raise ValueError(f"stage2_stop_at={stage2_stop_at}: expected a multiple of checkpoint_every="
                                     f"{every} in 1..{total}")
                done = checkpoints(Path(run.stage2.output_dir))
                stop = max(0, stage2_stop_at - (int(done[-1].name.split("-")[1]) if done else 0))
            return train(run, Stage2Runner(), progress=progress, stop_after=stop).last_metrics

        timed(f"stage2_{tag}", stage2)
    spec = eval_spec(cfg)
    if "eval" in steps:
        from wamcore.export.loader import load_policy
        from wamcore.train.tracking import log_eval_summaries

        def evaluate():
            found = {int(p.name.split("-")[1]): p for p in checkpoints(Path(run.stage2.output_dir))}
            if not found:
                raise RuntimeError(f"{run.stage2.output_dir}: no stage-2 checkpoint to evaluate")
            # the last checkpoint first: it is the result; the curve's points follow
            wanted = [max(found)] + sorted(set(cfg.eval_checkpoints) & set(found))
            rows, logged = {}, []
            for step in dict.fromkeys(wanted):
                folder = out / "eval" / tag / f"step-{step:08d}"
                curve = step != max(found) and cfg.curve_trials is not None
                use = spec.model_copy(update={"trials_per_task": min(cfg.curve_trials, spec.trials_per_task)}) \
                    if curve else spec
                summary = run_eval(load_policy(found[step]), use, folder, workers=cfg.sim_workers,
                                   video=step == max(found), video_fps=cfg.video_fps, progress=progress,
                                   mujoco_gl=mujoco_gl,
                                   policy_info={"policy": str(found[step]), "name": run.policy.name})
                logged.append((found[step], summary))
                rows[step] = summary["pooled"]
            log_eval_summaries(logged)  # to the stage-2 tracker run, when it has one: in step order
            return rows

        timed(f"eval_{tag}", evaluate)
    if "val" in steps:
        from wamcore.eval.protocol import episodes_in, provenance, write_provenance
        from wamcore.export.loader import load_policy

        def validate():
            found = {int(p.name.split("-")[1]): p for p in checkpoints(Path(run.stage2.output_dir))}
            if not found:
                raise RuntimeError(f"{run.stage2.output_dir}: no stage-2 checkpoint to evaluate")
            wanted = [max(found)] + sorted(set(cfg.eval_checkpoints) & set(found))
            rows = {}
            for split in cfg.val:
                vspec = val_spec(cfg, split)
                for step in dict.fromkeys(wanted):
                    folder = out / "eval" / "val" / split.name / tag / f"step-{step:08d}"
                    curve = step != max(found) and cfg.curve_trials is not None
                    use = vspec.model_copy(update={"trials_per_task": min(cfg.curve_trials, split.trials)}) \
                        if curve else vspec
                    start, before = provenance(), episodes_in(folder)
                    summary = run_eval(load_policy(found[step]), use, folder, workers=cfg.sim_workers,
                                       video=step == max(found), video_fps=cfg.video_fps, progress=progress,
                                       mujoco_gl=mujoco_gl,
                                       policy_info={"policy": str(found[step]), "name": run.policy.name})
                    write_provenance(folder, start, before)
                    rows[f"{split.name}/{step}"] = summary["pooled"]
            return rows

        timed(f"val_{tag}", validate)
    if "test" in steps:
        from wamcore.eval.protocol import (
            check_test_allowed,
            close_test_evaluation,
            episodes_in,
            open_test_evaluation,
            provenance,
            write_provenance,
        )
        from wamcore.export.loader import load_policy

        def test():
            step = cfg.test_checkpoint
            check_test_allowed(out, tag, step, allow_test_reuse)  # first: a refused call touches nothing
            found = {int(p.name.split("-")[1]): p for p in checkpoints(Path(run.stage2.output_dir))}
            if step not in found:
                raise RuntimeError(f"{run.stage2.output_dir}: no checkpoint step-{step:08d} (size.test_checkpoint) "
                                   "to evaluate on test; train stage 2 to it first")
            policy = load_policy(found[step])  # before the ledger counts anything: a bad checkpoint costs no test
            entry, folder = open_test_evaluation(out, tag, step, allow_test_reuse)
            start, before = provenance(), episodes_in(folder)
            summary = run_eval(policy, test_spec(cfg), folder, workers=cfg.sim_workers, video=True,
                               video_fps=cfg.video_fps, progress=progress, mujoco_gl=mujoco_gl,
                               policy_info={"policy": str(found[step]), "name": run.policy.name})
            write_provenance(folder, start, before)
            close_test_evaluation(out, entry["n"], summary)
            return {"folder": str(folder), "n": entry["n"], **summary["pooled"]}

        timed(f"test_{tag}", test)
    if "own" in steps:
        from wamcore.export.loader import load_policy

        def own():
            found = {int(p.name.split("-")[1]): p for p in checkpoints(Path(run.stage2.output_dir))}
            if not found:
                raise RuntimeError(f"{run.stage2.output_dir}: no stage-2 checkpoint to evaluate")
            step = max(found)
            summary = run_eval(load_policy(found[step]), own_spec(cfg), out / "eval" / f"own_{tag}" / f"step-{step:08d}",
                               workers=cfg.sim_workers, video=True, video_fps=cfg.video_fps, progress=progress,
                               mujoco_gl=mujoco_gl, policy_info={"policy": str(found[step]), "name": run.policy.name})
            return {step: summary["pooled"]}

        timed(f"own_{tag}", own)
    if "baseline" in steps and cfg.has_protocol:
        from wamcore.eval.policies import ReplayPolicy

        def protocol_baselines():
            # the fair memorisation baseline replays the clean recording of the same placements (a
            # noise-injected recording's labels were executed with noise); not a policy choice, so
            # the test ledger does not count it
            source = out / ("dataset_clean" if cfg.record_noise is not None else "dataset")
            if not source.is_dir():
                raise RuntimeError(f"{source}: no clean recording for the replay baseline; run --steps record_clean")
            rows = {}
            for name, mode, use in protocol_baseline_runs(cfg):
                policy = ReplayPolicy(source, mode, horizon=use.actions_per_chunk)
                rows[name] = run_eval(policy, use.model_copy(update={"render_cameras": False}), out / "eval" / name,
                                      workers=cfg.sim_workers, progress=progress, mujoco_gl=mujoco_gl,
                                      policy_info={"policy": f"replay:{source}:{mode}",
                                                   "name": f"replay-{mode}"})["pooled"]
            return rows

        timed("baseline", protocol_baselines)
    elif "baseline" in steps:
        from wamcore.eval.policies import ReplayPolicy

        def baselines():
            rows = {}
            for mode in cfg.baseline_replays:
                policy = ReplayPolicy(out / "dataset", mode, horizon=spec.actions_per_chunk)
                blind = spec.model_copy(update={"render_cameras": False})
                rows[mode] = run_eval(policy, blind, out / "eval" / f"replay_{mode}", workers=cfg.sim_workers,
                                      progress=progress, mujoco_gl=mujoco_gl,
                                      policy_info={"policy": f"replay:{out / 'dataset'}:{mode}",
                                                   "name": f"replay-{mode}"})["pooled"]
            return rows

        timed("baseline", baselines)
    if "plot" in steps:
        report["plot"] = plot_success_vs_steps(out)
    if cfg.has_protocol:
        from wamcore.eval.protocol import ledger_summary

        report["test_ledger"] = ledger_summary(out)
    return {"out": str(out), "timings_s": timings, **report}


def plot_success_vs_steps(out: str | Path) -> dict[str, Any]:
    """Success rate per suite against the stage-2 step of every evaluated checkpoint (both arms
    when the ablation was evaluated), with the replay baselines as horizontal lines; writes
    ``success_vs_steps.json`` and ``.png`` in ``out``."""
    from wamcore.demo.report import _pyplot
    from wamcore.eval.results import read_records

    out = Path(out)
    points: dict[str, list[dict[str, Any]]] = {}
    # the official keys' curve (sizes without a protocol) and each validation set's
    arms = [(tag, out / "eval" / tag) for tag in ("subgoal", "no_subgoal")]
    arms += [(f"{v.name}/{a.name}", a) for v in sorted((out / "eval" / "val").glob("val*"))
             for a in sorted(v.iterdir()) if a.is_dir() and not a.name.startswith("replay_")]
    for name, arm in arms:
        for folder in sorted(arm.glob("step-*")):
            if not (folder / "results.jsonl").is_file():
                continue
            rows = read_records(folder)
            for suite in sorted({r["suite"] for r in rows}):
                got = [bool(r["success"]) for r in rows if r["suite"] == suite]
                points.setdefault(f"{name}/{suite}", []).append(
                    {"step": int(folder.name.split("-")[1]), "episodes": len(got), "successes": sum(got),
                     "success_rate": sum(got) / len(got)})
    baselines = {}
    replays = [(f"replay_{mode}", out / "eval" / f"replay_{mode}") for mode in ("nearest", "first")]
    replays += [(f"{f.parent.name}/{f.name}", f) for f in sorted((out / "eval" / "val").glob("val*/replay_*"))]
    for name, folder in replays:
        if (folder / "results.jsonl").is_file():
            rows = read_records(folder)
            for suite in sorted({r["suite"] for r in rows}):
                got = [bool(r["success"]) for r in rows if r["suite"] == suite]
                baselines[f"{name}/{suite}"] = sum(got) / len(got)
    if not points:
        raise RuntimeError(f"{out / 'eval'}: no evaluated checkpoint to plot (run the eval step first)")
    result = {"points": points, "baselines": baselines}
    atomic_write_json(out / "success_vs_steps.json", result)
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for name, pts in sorted(points.items()):
        pts = sorted(pts, key=lambda p: p["step"])
        ax.plot([p["step"] for p in pts], [100 * p["success_rate"] for p in pts], marker="o",
                linestyle="--" if "no_subgoal" in name else "-",
                label=f"{name} (n={pts[-1]['episodes']} at the last step)")
    for name, rate in sorted(baselines.items()):
        ax.axhline(100 * rate, linewidth=0.8, linestyle=":", color="grey")
        # at the left edge whatever the step range (x = 0 is off the axis when the first point is at 1,000)
        ax.annotate(f"{name} {100 * rate:.0f} %", (0.01, 100 * rate), xycoords=("axes fraction", "data"),
                    fontsize=7, color="grey", va="bottom")
    ax.set_xlabel("stage-2 step")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-3, 103)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    from wamcore.io import atomic_path

    with atomic_path(out / "success_vs_steps.png") as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    return {"json": str(out / "success_vs_steps.json"), "png": str(out / "success_vs_steps.png")}

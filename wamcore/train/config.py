"""Run configs: the policy plus what stage 1 and stage 2 train on and how."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, NonNegativeInt, PositiveFloat, PositiveInt, ValidationError, model_validator

from wamcore.errors import invalid_message
from wamcore.policy.config import ConfigError, PolicyConfig, read_config_file
from wamcore.specs import StrictModel


class DataSpec(StrictModel):
    """Where the LeRobot v3 dataset is and how samples are cut from it."""

    dataset: str
    #: frames between t and t + Delta (the Stage-1 pair and the Stage-2 subgoal)
    delta: PositiveInt = 8
    image_size: PositiveInt | None = None
    #: episodes held out for validation (the last ones)
    val_episodes: int = Field(default=0, ge=0)
    num_workers: int = Field(default=0, ge=0)
    #: Stage 1 only: cache DINOv3 features here (keyed by encoder, image size and resize,
    #: camera, the dataset's contents and the frame; see wamcore.vision.cache)
    feature_cache: str | None = None
    #: decode every camera frame once, at image_size, into memory-mapped arrays here (both stages)
    frame_cache: str | None = None


class OptimSpec(StrictModel):
    """AdamW with one learning rate per module group (appendix A)."""

    lr_backbone: PositiveFloat = 1e-4
    lr_expert: PositiveFloat = 1e-4
    lr_world: PositiveFloat = 3e-4
    lr_mapper: PositiveFloat = 1e-4
    weight_decay: float = Field(default=0.01, ge=0)
    betas: tuple[float, float] = (0.9, 0.95)
    eps: PositiveFloat = 1e-8
    grad_clip: PositiveFloat = 1.0
    warmup_steps: int = Field(default=0, ge=0)
    schedule: Literal["constant", "cosine"] = "constant"


class HealthSpec(StrictModel):
    """The health report written at every checkpoint (``stage1_health.json`` /
    ``stage2_health.json`` beside the metrics; wamcore.world.health), from held-out episodes."""

    #: None: when data.val_episodes > 0 (else a warning says it is skipped); True: required
    #: (no held-out episodes is then an error); False: off
    check: bool | None = None
    #: held-out pairs the report is computed on (evenly spaced over the held-out episodes)
    max_pairs: PositiveInt = 512
    #: training pairs the stage-1 linear probe (z -> action chunk) is fitted on
    probe_pairs: PositiveInt = 2048
    #: stage 1 ends with an error (CollapsedLatentError) when fewer dims are active ...
    min_active_dims: int = Field(default=2, ge=0)
    #: ... or the decoder's future error with the true z exceeds this times its error with the z
    #: of another held-out episode ...
    max_true_over_shuffled: PositiveFloat = 0.8
    #: ... or with the z of a distant frame (>= 4 Delta) of the same episode (a z that only says
    #: which episode or layout a frame is from ties this one) ...
    max_true_over_shuffled_same_episode: PositiveFloat = 0.8
    #: ... or a linear probe from z explains less than this R² of the held-out translation actions
    min_probe_r2: float = Field(default=0.3, le=1.0)
    #: keep a stage-1 run whose latent is unused (saved with the run)
    allow_collapsed_latent: bool = False


class AugmentSpec(StrictModel):
    """Stage-2 image augmentation, at training time only (inference never sees it). Stage 1
    trains on cached frozen features, so it has none: ``stage1.augment`` is an error."""

    #: random shift (DrQ): pad every view by this many pixels (edge replicated) and crop back
    #: at a random offset per sample; the main view's future frame gets the same offset
    random_shift: NonNegativeInt = 0
    #: brightness and contrast each scaled by a factor drawn from [1 - j, 1 + j] per sample
    color_jitter: float = Field(default=0.0, ge=0.0, lt=1.0)

    @property
    def enabled(self) -> bool:
        return self.random_shift > 0 or self.color_jitter > 0


class InstructionVariationSpec(StrictModel):
    """Stage-2 instruction variation: a share of the samples reads its instruction rephrased by
    one of ``templates``, filled with the fields ``pattern`` reads off the recorded instruction
    (LIBERO-PRO's ``_lan`` suites paraphrase every instruction). Off by default."""

    #: how a recorded instruction reads, fields in braces: "pick up the {object} and place it in the {container}"
    pattern: str | None = None
    #: rephrasings that use every field of the pattern: "grab the {object} and put it into the {container}"
    templates: tuple[str, ...] = ()
    #: the share of samples rephrased (0: never)
    probability: float = Field(default=0.0, ge=0.0, le=1.0)

    @model_validator(mode="after")
    def _complete(self) -> "InstructionVariationSpec":
        import string

        if not self.templates and self.probability == 0:
            return self
        if not self.templates or self.pattern is None:
            raise ValueError("stage2.instructions: give both pattern and templates, and a probability > 0 "
                             f"(got pattern={self.pattern!r}, {len(self.templates)} templates)")
        if self.probability == 0:
            raise ValueError("stage2.instructions.probability is 0: no sample would be rephrased")
        fields = [f for _, f, _, _ in string.Formatter().parse(self.pattern) if f]
        if not fields or len(set(fields)) != len(fields):
            raise ValueError(f"stage2.instructions.pattern {self.pattern!r}: expected distinct named fields in braces, "
                             "such as {object}")
        for i, t in enumerate(self.templates):
            try:
                used = {f for _, f, _, _ in string.Formatter().parse(t) if f}
            except ValueError as e:
                raise ValueError(f"stage2.instructions.templates[{i}] {t!r}: {e}") from e
            left = [f for f in fields if f not in used]
            extra = sorted(used - set(fields))
            if left or extra:
                raise ValueError(f"stage2.instructions.templates[{i}] {t!r}: "
                                 + (f"leaves out {['{' + f + '}' for f in left]} (the task's "
                                    f"{' and '.join(left)}, which the instruction must keep)" if left else "")
                                 + ("; " if left and extra else "")
                                 + (f"uses {extra}, which the pattern does not read" if extra else ""))
        return self

    @property
    def enabled(self) -> bool:
        return bool(self.templates) and self.probability > 0

    def fields(self, instruction: str) -> dict[str, str] | None:
        """The pattern's fields of ``instruction`` (case and surrounding space ignored), or None."""
        import re
        import string

        parts = []
        for literal, field, _, _ in string.Formatter().parse(self.pattern or ""):
            parts.append(re.escape(literal))
            if field:
                parts.append(f"(?P<{field}>.+?)")
        m = re.fullmatch("".join(parts), instruction.strip(), flags=re.IGNORECASE)
        return None if m is None else m.groupdict()

    def rephrase(self, instruction: str, template: int) -> str:
        fields = self.fields(instruction)
        if fields is None:
            raise ValueError(f"stage2.instructions.pattern {self.pattern!r} does not read {instruction!r}")
        return self.templates[template].format(**fields)


class SamplingSpec(StrictModel):
    """How often a step draws each training sample. Uniform by default; ``start_frames`` > 0 draws
    the samples at an episode's first frames ``start_weight`` times as often as the rest: where
    the layout decides which way the arm heads, and later frames' state already says it."""

    #: samples whose frame index t is below this count (0: uniform sampling)
    start_frames: NonNegativeInt = 0
    #: how many times each such sample appears in an epoch (1: uniform sampling)
    start_weight: PositiveInt = 1
    #: count the frames from the gripper command's last change of sign too (the action's last
    #: dimension), not only from the episode's start: the carry after a grasp starts a phase
    at_gripper_changes: bool = False
    #: episode index -> how many times its samples are listed (others once; multiplies the start
    #: weight): evens out how often each layout is seen when a recording shows some more than others
    episode_repeats: dict[NonNegativeInt, PositiveInt] = {}

    @property
    def enabled(self) -> bool:
        return (self.start_frames > 0 and self.start_weight > 1) or bool(self.episode_repeats)


class EmaSpec(StrictModel):
    """An exponential moving average of the trainable weights, saved in every checkpoint
    (``ema.safetensors``) and used by evaluation, serving and export where the checkpoint has
    one (their ``weights`` option: ``auto``, ``raw`` or ``ema``). Stage 2 only: ``stage1.ema`` is an error."""

    #: None: off; else the per-step decay, in (0, 1) (0.999: an average over about 1,000 steps)
    decay: float | None = Field(default=None, gt=0.0, lt=1.0)
    #: decay of update n is min(decay, (1 + n) / (10 + n)): the random initial weights fade fast
    warmup: bool = True

    @property
    def enabled(self) -> bool:
        return self.decay is not None


#: where training metrics go; JSONL (metrics.jsonl) is always written and stays the source of truth
LOG_TARGETS = ("jsonl", "tensorboard", "wandb")


class TrackerSpec(StrictModel):
    """The experiment tracker's run (TensorBoard and W&B; see wamcore.train.tracking)."""

    project: str = Field(default="wamcore", min_length=1)
    #: default: the stage and the run folder's name
    run_name: str | None = None
    tags: tuple[str, ...] = ()
    #: W&B's mode: offline writes the run under the run folder for a later ``wandb sync``
    mode: Literal["offline", "online", "disabled"] = "offline"
    #: where the trackers write (default: the run folder)
    dir: str | None = None


class FrozenWorldSpec(StrictModel):
    """Stage 2 with another run's latent world model, frozen: the paper's third level of
    portability (one decoder D shared across backbone families)."""

    #: a stage-1 or stage-2 checkpoint folder holding world.* (teacher, decoder, state head)
    checkpoint: str
    #: sha256 of its world.* tensors (:func:`wamcore.train.stages.world_digest`); another D is refused
    digest: str = Field(pattern=r"^sha256:[0-9a-f]{64}$")


class TrainSpec(StrictModel):
    steps: PositiveInt = 1000
    #: global batch (split evenly across ranks)
    batch_size: PositiveInt = 8
    seed: int = 0
    optim: OptimSpec = OptimSpec()
    output_dir: str
    log_every: PositiveInt = 10
    checkpoint_every: PositiveInt = 500
    keep_checkpoints: PositiveInt = 2
    device: Literal["auto", "cpu", "cuda"] = "auto"
    #: bf16 autocast on CUDA when "auto"; never on CPU unless "bf16"
    autocast: Literal["auto", "none", "bf16"] = "auto"
    #: stage 2: the stage-1 checkpoint whose world model (teacher + decoder) starts the policy
    init_from: str | None = None
    #: stage 2 without init_from: distil against a random frozen teacher on purpose (else an error)
    allow_random_teacher: bool = False
    #: stage 2: the world model (teacher and decoder D) of another run, loaded and kept frozen
    #: (policy.freeze.groups.decoder must be "frozen"); instead of init_from
    world_from: FrozenWorldSpec | None = None
    #: resume even though this config differs from the checkpoint's (the change is logged in
    #: config_changes.jsonl); otherwise such a resume is an error naming the fields
    allow_config_change: bool = False
    health: HealthSpec = HealthSpec()
    augment: AugmentSpec = AugmentSpec()
    #: stage 2: instruction variation (paraphrase templates), saved with the run
    instructions: InstructionVariationSpec = InstructionVariationSpec()
    sampling: SamplingSpec = SamplingSpec()
    ema: EmaSpec = EmaSpec()
    #: experiment tracking besides metrics.jsonl: any of jsonl, tensorboard, wandb (pip install 'wamcore[tracking]')
    log: tuple[Literal["jsonl", "tensorboard", "wandb"], ...] = ("jsonl",)
    tracker: TrackerSpec = TrackerSpec()

    @model_validator(mode="after")
    def _jsonl_kept(self) -> "TrainSpec":
        if "jsonl" not in self.log:
            raise ValueError(f"log={list(self.log)}: metrics.jsonl is the source of truth and is always written; "
                             "keep 'jsonl' in the list")
        return self


class RunConfig(StrictModel):
    policy: PolicyConfig
    data: DataSpec
    stage1: TrainSpec | None = None
    stage2: TrainSpec | None = None

    @model_validator(mode="after")
    def _some_stage(self) -> "RunConfig":
        if self.stage1 is None and self.stage2 is None:
            raise ValueError("give at least one of stage1 and stage2")
        # TrainSpec is shared, but stage 1 reads neither (it trains on frozen features and
        # stage 2 loads its raw weights): accepting them would be a silent no-op
        if self.stage1 is not None and self.stage1.augment.enabled:
            raise ValueError(f"stage1.augment={self.stage1.augment.model_dump()}: stage 1 has no image augmentation "
                             "(it trains on frozen DINOv3 features); remove it, or set stage2.augment")
        if self.stage1 is not None and self.stage1.instructions.enabled:
            raise ValueError("stage1.instructions: stage 1 reads no instruction (it trains on frozen features); "
                             "set stage2.instructions")
        if self.stage1 is not None and self.stage1.world_from is not None:
            raise ValueError("stage1.world_from: stage 1 learns the world model; a frozen one is loaded in stage 2 "
                             "(stage2.world_from)")
        s2 = self.stage2
        if s2 is not None and s2.world_from is not None:
            if s2.init_from:
                raise ValueError(f"stage2.world_from and stage2.init_from both name a world model "
                                 f"({s2.world_from.checkpoint!r}, {s2.init_from!r}); give one")
            if self.policy.freeze.groups.get("decoder") != "frozen":
                raise ValueError(f"stage2.world_from loads a frozen decoder D, but policy.freeze.groups.decoder is "
                                 f"{self.policy.freeze.groups.get('decoder', self.policy.freeze.default)!r}: the "
                                 "optimiser would update it; set policy.freeze.groups.decoder: frozen")
        if self.stage1 is not None and self.stage1.ema.enabled:
            raise ValueError(f"stage1.ema.decay={self.stage1.ema.decay}: stage 1 keeps no moving average (stage 2 "
                             "starts from its raw weights); remove stage1.ema, or set stage2.ema.decay")
        return self

    def stage(self, name: Literal["stage1", "stage2"]) -> TrainSpec:
        spec = getattr(self, name)
        if spec is None:
            raise ConfigError(f"the run config has no {name!r} section")
        return spec


def load_run_config(path: str | Path, overrides: list[str] | None = None) -> RunConfig:
    """The run config in ``path``, with ``--set KEY=VALUE`` overrides applied and validated."""
    data = read_config_file(path)
    if overrides:
        from wamcore.overrides import apply_overrides, parse_overrides, validate

        parsed = parse_overrides(overrides)
        return validate(RunConfig, apply_overrides(data, parsed, RunConfig), parsed, str(path))
    try:
        return RunConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(invalid_message(str(path), "run config", exc, RunConfig)) from exc


def with_overrides(base: dict, overrides: list[str] | None, source: str = "--set") -> RunConfig:
    """A run config a command builds (``learn``, ``demo``) with ``--set`` overrides applied.

    Stage 2 starts from stage 1's last checkpoint: when ``stage1.steps`` or ``stage1.output_dir``
    is overridden and ``stage2.init_from`` is not, ``init_from`` follows them."""
    from wamcore.overrides import apply_overrides, parse_overrides, validate

    parsed = parse_overrides(overrides)
    merged = apply_overrides(base, parsed, RunConfig)
    s1, s2 = merged.get("stage1") or {}, merged.get("stage2") or {}
    if s2.get("init_from") and s1.get("output_dir") and not any(k == "stage2.init_from" for k, _ in parsed):
        s2["init_from"] = str(Path(s1["output_dir"]) / "checkpoints" / f"step-{int(s1.get('steps', 1000)):08d}")
    return validate(RunConfig, merged, parsed, source)

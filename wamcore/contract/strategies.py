"""Hypothesis strategies for canonical batches, drawn from what an adapter supports."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from hypothesis import strategies as st

from wamcore.adapter import MAIN_VIEW, CanonicalBatch

#: words in several scripts, so instructions exercise non-ASCII tokenization
_WORDS = [
    "pick", "up", "the", "black", "bowl", "and", "place", "it", "on", "plate", "open", "drawer",
    "turn", "stove", "put", "ketchup", "basket", "between", "cabinet", "top",
    "ボウル", "を", "置く", "把", "碗", "放在", "盘子", "上", "ouvre", "tiroir", "é", "über", "Schüssel",
    "🍅", "—", "«", "»",
]


#: how people write instructions for a robot: sentences, steps on separate lines, numbers,
#: units, quotes, stray whitespace
_WRITTEN = [
    "Pick up the black bowl and place it on the plate.",
    "put the 2nd mug in the basket",
    "Open the top drawer, then put the bowl inside.",
    "1. pick up the ketchup\n2. place it in the basket",
    "Move the can 10 cm to the left",
    "  turn on the stove ",
    "put the bowl\ton the plate",
    "Pick up the 'alphabet soup' and put it in the basket!",
    "PUT THE MUG ON THE PLATE",
    "pick up the bowl\n",
    "Robot: close the microwave door. Thanks",
    "把碗放在盘子上。",
]


def written_instructions(lines: int = 2) -> st.SearchStrategy[str]:
    """Instructions as people write them (see ``_WRITTEN``), up to ``lines`` of them."""
    one = st.sampled_from(_WRITTEN)
    if lines < 2:
        return one
    return st.one_of(one, st.tuples(one, one).map(lambda ab: f"{ab[0]}\n{ab[1]}"))


def instructions(max_words: int = 60, words_only: bool = False) -> st.SearchStrategy[str]:
    """Short, long (past any token budget) and non-ASCII instructions, written ones (capitals,
    punctuation, digits, several lines, stray whitespace), plus raw text. ``words_only``:
    no raw text (nothing that looks like markup), and ``max_words`` words or one written
    line, so that the instruction fits any token limit of 96 byte-level tokens or more."""
    words = st.lists(st.sampled_from(_WORDS), min_size=1, max_size=max_words).map(" ".join)
    if words_only:
        return st.one_of(words, written_instructions(lines=1))
    raw = st.text(min_size=1, max_size=80)
    return st.one_of(words, written_instructions(), raw)


_ASCII_WORDS = [w for w in _WORDS if w.isascii() and w.isalpha()]


@st.composite
def ascii_instruction_pairs(draw, max_chars: int = 90) -> tuple[str, str]:
    """Two ASCII instructions of at most ``max_chars`` characters (so within any limit of
    that many tokens) sharing a long prefix and differing only in the last word, which may
    stand on a line of its own or after a comma or full stop, as written steps do."""
    words: list[str] = []
    while True:
        w = draw(st.sampled_from(_ASCII_WORDS), label="word")
        if len(" ".join(words + [w])) > max_chars - 10:
            break
        words.append(w)
    last = draw(st.lists(st.sampled_from(["bowl", "plate", "drawer", "stove", "basket", "mug"]), min_size=2,
                         max_size=2, unique=True), label="last_words")
    prefix = " ".join(words)
    sep = draw(st.sampled_from(["\n", " ", ", then the ", ". Then the "]), label="separator")
    if len(prefix) + len(sep) + 6 > max_chars:
        sep = " "
    return f"{prefix}{sep}{last[0]}", f"{prefix}{sep}{last[1]}"


def non_square_sizes() -> st.SearchStrategy[tuple[int, int]]:
    """(height, width) of non-square images, tall and wide, several sizes."""
    return st.tuples(st.integers(16, 96), st.integers(16, 96)).filter(lambda hw: hw[0] != hw[1])


#: frame sizes robot cameras deliver (LIBERO 128x128, 224x224 crops, 4:3 and 16:9 sensors)
CAMERA_SIZES = ((128, 128), (224, 224), (240, 320), (180, 320), (256, 256), (96, 160), (480, 640))


def image_sizes() -> st.SearchStrategy[tuple[int, int]]:
    """Small test sizes of any aspect ratio, and what cameras deliver."""
    return st.one_of(st.tuples(st.integers(16, 72), st.integers(16, 72)), st.sampled_from(CAMERA_SIZES))


#: image contents: full-range noise, and what a camera sees (smooth gradients, flat walls,
#: dark and over-exposed frames, objects on a table)
IMAGE_KINDS = ("noise", "scene", "smooth", "flat", "dark", "bright")


def _render(kind: str, b: int, h: int, w: int, gen: torch.Generator) -> torch.Tensor:
    if kind == "noise":
        return torch.randint(0, 256, (b, h, w, 3), generator=gen, dtype=torch.uint8)
    ys = torch.linspace(0, 1, h).view(1, h, 1, 1)
    xs = torch.linspace(0, 1, w).view(1, 1, w, 1)
    base = torch.rand(b, 1, 1, 3, generator=gen)
    slope = torch.rand(b, 1, 1, 3, generator=gen) - 0.5
    img = base + slope * (ys + xs)
    if kind == "scene":  # a few flat-coloured boxes on a shaded table
        for _ in range(3):
            y0 = int(torch.randint(0, max(h - 4, 1), (1,), generator=gen))
            x0 = int(torch.randint(0, max(w - 4, 1), (1,), generator=gen))
            img[:, y0: y0 + max(h // 4, 2), x0: x0 + max(w // 4, 2)] = torch.rand(b, 1, 1, 3, generator=gen)
    elif kind == "flat":
        img = base.expand(b, h, w, 3)
    elif kind == "dark":
        img = img * 0.06
    elif kind == "bright":
        img = 0.9 + img * 0.3
    noise = (torch.rand(b, h, w, 3, generator=gen) - 0.5) * (2.0 / 255.0)  # sensor noise of +-1 level
    return ((img + noise).clamp(0, 1) * 255).round().to(torch.uint8)


@dataclass(frozen=True)
class BatchRecipe:
    """A batch described by small numbers, so examples print readably and build fast."""

    instructions: tuple[str, ...]
    views: tuple[str, ...]
    height: int
    width: int
    image_seed: int
    wrist_present: tuple[bool, ...] | None
    #: (height, width) per view where the views differ (None: every view is height x width)
    view_sizes: tuple[tuple[int, int], ...] | None = None
    kind: str = "noise"

    @property
    def batch_size(self) -> int:
        return len(self.instructions)

    def size_of(self, view: str) -> tuple[int, int]:
        if self.view_sizes is None:
            return self.height, self.width
        return self.view_sizes[self.views.index(view)]

    def build(self) -> CanonicalBatch:
        gen = torch.Generator().manual_seed(self.image_seed)
        images = {v: _render(self.kind, self.batch_size, *self.size_of(v), gen) for v in self.views}
        mask = {}
        if self.wrist_present is not None and "wrist" in self.views:
            mask["wrist"] = torch.tensor(self.wrist_present, dtype=torch.bool)
        return CanonicalBatch(instructions=list(self.instructions), images=images, view_mask=mask)


@st.composite
def batch_recipes(draw, supported_views: tuple[str, ...], min_batch: int = 1, max_batch: int = 3,
                  words_only: bool = False, views_differ: bool = False) -> BatchRecipe:
    """``views_differ``: every supported view, each of its own size and aspect ratio."""
    b = draw(st.integers(min_batch, max_batch), label="batch_size")
    text = instructions(max_words=8, words_only=True) if words_only else instructions()
    texts = tuple(draw(st.lists(text, min_size=b, max_size=b), label="instructions"))
    optional = [v for v in supported_views if v != MAIN_VIEW]
    if views_differ:
        extra = list(optional)
    else:
        extra = draw(st.lists(st.sampled_from(optional), unique=True, max_size=len(optional)),
                     label="extra_views") if optional else []
    views = (MAIN_VIEW, *extra)
    h, w = draw(image_sizes(), label="size")
    sizes = None
    if len(views) > 1 and (views_differ or draw(st.booleans(), label="views_differ")):  # a wrist camera's own size
        other = image_sizes().filter(lambda hw: hw[0] * w != hw[1] * h)  # another aspect ratio
        sizes = ((h, w), *(draw(other, label=f"size_{v}") for v in views[1:]))
    seed = draw(st.integers(0, 2**16), label="image_seed")
    kind = draw(st.sampled_from(IMAGE_KINDS), label="image_kind")
    present = None
    if "wrist" in views and draw(st.booleans(), label="mask_wrist"):
        present = tuple(draw(st.lists(st.booleans(), min_size=b, max_size=b), label="wrist_present"))
    return BatchRecipe(texts, views, h, w, seed, present, sizes, kind)


def hidden_sizes() -> st.SearchStrategy[int]:
    """Backbone widths the tiny presets must accept."""
    return st.sampled_from([16, 32, 48, 64])


def core_widths() -> st.SearchStrategy[int]:
    return st.sampled_from([16, 24, 32, 64, 96])


#: ``backbone.image_size`` values (each compared with its double): multiples of 16, the patch
#: grid of most towers; an adapter refuses one it cannot tile with a SpecError naming the field
SPEC_IMAGE_SIZES = (32, 48, 64)


def query_layouts() -> st.SearchStrategy:
    """The default layout and one that changes both counts and the order (``flow_first``)."""
    from wamcore.contract.clauses._base import LAYOUTS

    return st.sampled_from(LAYOUTS)

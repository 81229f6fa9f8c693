"""Flag helpers shared by the ``wamcore`` commands (so one word means one thing across them)."""

from __future__ import annotations

import argparse
import sys


class Deprecated(argparse.Action):
    """An old spelling of ``new_flag``: works as before, with a note on stderr naming the new one."""

    def __init__(self, option_strings, dest, new_flag: str, **kwargs):
        self.new_flag = new_flag
        super().__init__(option_strings, dest, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"{parser.prog}: {option_string} is deprecated, use {self.new_flag}", file=sys.stderr)
        setattr(namespace, self.dest, True if self.nargs == 0 else values)


def add_no_progress(p: argparse.ArgumentParser, what: str = "no progress bars") -> None:
    """``--no-progress``, and ``--quiet`` as its deprecated spelling: ``-q/--quiet`` before
    the command sets the log level."""
    p.add_argument("--no-progress", action="store_true", help=what)
    p.add_argument("--quiet", dest="no_progress", nargs=0, action=Deprecated, new_flag="--no-progress",
                   help="deprecated spelling of --no-progress")


def add_trust_remote_code(p: argparse.ArgumentParser) -> None:
    """``--trust-remote-code``: the only way to build a checkpoint's or export's backbone with the
    remote code its saved config allows; without it every folder and hub id loads with it off."""
    p.add_argument("--trust-remote-code", action="store_true",
                   help="build the backbone with the model code its saved config points to (off by default for "
                        "every checkpoint, export and hub id, whatever the saved config says)")


#: inference-only fields of a checkpoint or export, as flags: (flag, field, metavar, help)
INFERENCE_FLAGS = (
    ("--sample-temperature", "sample_temperature", "T",
     "scale of the flow expert's starting noise (0: deterministic chunks); default: saved"),
    ("--chunk-ensemble", "chunk_ensemble", "W",
     "blend each replan with the previous chunk's overlap, weight W in [0, 1); default: saved"),
    ("--guidance-scale", "guidance_scale", "S",
     "language classifier-free guidance v_u + S (v_c - v_u) (1: off; needs a policy trained with "
     "loss.instruction_dropout > 0); default: saved"),
)


def add_learned_policy_args(p: argparse.ArgumentParser) -> None:
    """The group of flags that apply to a checkpoint or export ``--policy`` (eval and serve)."""
    g = p.add_argument_group("a checkpoint or export --policy")
    g.add_argument("--weights", choices=["auto", "raw", "ema"], default="auto",
                   help="a checkpoint's raw weights or their moving average (train.ema); auto: the average "
                        "where the checkpoint has one")
    for flag, _, metavar, text in INFERENCE_FLAGS:
        g.add_argument(flag, type=float, metavar=metavar, help=text)
    add_trust_remote_code(g)


def inference_from_args(args: argparse.Namespace) -> dict[str, float]:
    """The inference fields the command line replaces (none given: the saved ones)."""
    return {field: getattr(args, field) for _, field, _, _ in INFERENCE_FLAGS if getattr(args, field) is not None}

"""Options that several commands share, for the core's commands and the plugins' alike.

Choices are ``str`` Enums: Typer turns them into click choices, so ``--help`` lists them
(``--device <auto|cpu|cuda>``) and a wrong value is refused with exit code 2 before the command's body
runs (no model loads, nothing is written). Commands pass ``.value`` on to the code below them.

One name per concept across commands: ``-n/--num-demos`` for the demos a command makes or keeps,
``--trials`` for benchmark trials, ``--image-size WxH`` for camera images, ``--seed`` defaults to 0, and
``-o/--out`` is the file written: a command that can name its output from its own options has a default
(``data generate``: ``data/<plugin>/...h5``; ``eval``: ``results.json``; ``predict`` and ``plan``: ``-``,
stdout), one that cannot (``train``, ``pretrain``, ``export``, ``data import``, ``data merge``) requires it.
Where JSON is written, ``-o -`` writes it to stdout.

Only ``enum`` and ``typer`` are imported here, so that ``taxpose --help`` stays instant.
"""

from __future__ import annotations

from enum import Enum

import typer


class Device(str, Enum):
    auto = "auto"
    cpu = "cpu"
    cuda = "cuda"


class Precision(str, Enum):
    auto = "auto"
    fp32 = "fp32"
    bf16 = "bf16"


def device_option(help: str = "Where the model runs (auto: cuda if available, else cpu).") -> Device:
    return typer.Option(Device.auto, "--device", help=help)


def precision_option(help: str = "auto (bf16 where the hardware is fast at it, else fp32), fp32 or bf16."
                     ) -> Precision:
    return typer.Option(Precision.auto, "--precision", help=help)


def image_size_option(default: str) -> str:
    return typer.Option(default, "--image-size", metavar="WxH", help="Camera resolution, width x height.")


def parse_image_size(text: str, option: str = "--image-size") -> tuple[int, int]:
    """``"640x480"`` -> (640, 480); a TaxposeError naming ``option`` otherwise."""
    from taxpose_cli.errors import TaxposeError

    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise TaxposeError(option, f"{text!r} is not WxH, e.g. 320x240") from None
    if width < 1 or height < 1:
        raise TaxposeError(option, f"{text!r}: width and height must be at least 1")
    return width, height


def hidden_alias(new: str, *old: str):
    """A hidden option spelt ``old`` that stands for ``new``: an old spelling that keeps working while
    ``--help`` shows only ``new``. Combine the two with :func:`merge_alias`."""
    return typer.Option(None, *old, hidden=True, help=f"Old spelling of {new}.")


def merge_alias(value, default, alias_value, old: str, new: str):
    """The value of option ``new`` given the value of its hidden alias ``old``: the alias's when it was given
    (refused when ``new`` was given too, i.e. differs from its ``default``), else ``value``."""
    if alias_value is None:
        return value
    if value != default:
        from taxpose_cli.errors import TaxposeError

        raise TaxposeError(old, f"is the old spelling of {new}: give one of them")
    return alias_value

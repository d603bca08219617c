"""The argparse value types of the command line's options (``HxW`` sizes, name and frame lists,
numbers and integers with their bounds), and the small helpers every command shares.
"""

from __future__ import annotations

import argparse
import math
import re
import sys
from collections.abc import Callable, Sequence

from ...io.images import FrameSize


# --------------------------------------------------------------------------------- argument types
def frame_size(text: str) -> FrameSize:
    """``"480x640"`` -> ``(480, 640)``."""
    match = re.fullmatch(r"(\d+)[xX](\d+)", text.strip())
    if match is None or 0 in (int(match[1]), int(match[2])):
        raise argparse.ArgumentTypeError(f"expected HEIGHTxWIDTH in pixels, such as 480x640, got {text!r}")
    return int(match[1]), int(match[2])


def name_list(choices: Sequence[str]) -> Callable[[str], list[str]]:
    """A parser of comma-separated names from ``choices``."""

    def parse(text: str) -> list[str]:
        names = [name.strip() for name in text.split(",") if name.strip()]
        unknown = [name for name in names if name not in choices]
        if unknown or not names:
            raise argparse.ArgumentTypeError(f"invalid choice {text!r} (choose from {', '.join(choices)})")
        return names

    return parse


def frame_indices(text: str) -> list[int]:
    """``"0,4,10-12"`` -> ``[0, 4, 10, 11, 12]``."""
    indices: list[int] = []
    for part in text.split(","):
        match = re.fullmatch(r"(\d+)(?:-(\d+))?", part.strip())
        if match is None or (match[2] is not None and int(match[2]) < int(match[1])):
            raise argparse.ArgumentTypeError(f"expected frame indices such as 0,4,10-12, got {text!r}")
        indices += range(int(match[1]), int(match[2] or match[1]) + 1)
    return indices


def positive_number(text: str) -> float:
    """A finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def even_iterations(text: str) -> int:
    """An even integer >= 2 (half of the iterations run at 1/16 and 1/8 resolution)."""
    if not re.fullmatch(r"\d+", text) or int(text) < 2 or int(text) % 2:
        raise argparse.ArgumentTypeError(f"expected an even integer >= 2, got {text!r}")
    return int(text)


def non_negative_number(text: str) -> float:
    """A finite number >= 0."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return value


def gpus_per_task(text: str) -> float | None:
    """``auto`` (``None``: ``bidastereo.distributed`` decides) or a number of GPUs >= 0."""
    if text == "auto":
        return None
    try:
        return non_negative_number(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected auto or a number >= 0, got {text!r}") from None


def non_negative_integer(text: str) -> int:
    """An integer >= 0."""
    if not re.fullmatch(r"\d+", text.strip()):
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return int(text)


def positive_integer(text: str) -> int:
    """An integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def progress_bar_wanted() -> bool:
    """A progress bar on a terminal only: in a log file or a pipe its redraws are noise around the one
    line that matters (an error, a summary)."""
    return sys.stderr.isatty()

"""A synthetic stereo view for the speed benchmarks: a random texture panning one pixel per frame."""

from __future__ import annotations

from collections.abc import Iterator


def panning_frames(count: int, height: int, width: int, seed: int) -> Iterator:
    """``count`` uint8 frames ``[3, height, width]``, made lazily (a stream, as from a reader)."""
    import torch

    generator = torch.Generator().manual_seed(seed)
    base = torch.randint(0, 256, (3, height, width + count), generator=generator, dtype=torch.uint8)
    for t in range(count):
        yield base[:, :, t : t + width].clone()

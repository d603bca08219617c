"""A long video in bounded memory: ``stream`` reads frames lazily and yields each disparity as
soon as it is final, holding about one window of frames whatever the video's length.

Run ``python examples/long_video_in_chunks.py [FRAMES]``: the frames come from a generator (as
they would from a camera or a decoder), and each disparity is reduced to one number as it
arrives, so nothing grows with the video.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator

import numpy as np

from bidastereo import StereoVideoModel
from bidastereo.training.synthetic import SceneOptions, generate_clip


def frames(count: int, chunk: int = 8) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """``(left, right)`` RGB uint8 ``[H, W, 3]`` pairs, made a chunk at a time (a stand-in for a decoder)."""
    for seed in range(1_000_100, 1_000_100 + (count + chunk - 1) // chunk):
        clip = generate_clip(seed, SceneOptions(height=64, width=64, frames=chunk))
        yield from zip(clip.left, clip.right)


def main(count: int) -> None:
    model = StereoVideoModel.from_pretrained("bidastereo-compact", device="cpu")
    pairs = (pair for _, pair in zip(range(count), frames(count)))  # exactly `count` pairs, read lazily
    # Settings left out are the checkpoint's (window 10, overlap 2 for this model); a frame's output
    # lags its input by up to `schedule.latency` frames, since bidirectional alignment needs future frames.
    for index, disparity in model.stream(pairs):  # (frame index, [H, W] float32 disparity), in order
        print(f"frame {index:4d}: median disparity {float(disparity.median()):6.2f} px")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 12)

"""Embedding ``predict`` in an application: disparity of a stereo video, then depth, then files.

Run ``python examples/embed_predict.py [OUT]``: it makes a small synthetic stereo clip (so it
needs no data), predicts its disparity with the packaged compact model, turns it into depth and
writes one float32 ``.npy`` file of each per frame, plus a colour picture of the first frame.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

from bidastereo import StereoVideoModel
from bidastereo.io import colorize_disparity, write_npy_disparity, write_rgb_png
from bidastereo.training.synthetic import SceneOptions, generate_clip

FOCAL_PX, BASELINE_M = 120.0, 0.1  # your camera: focal length in pixels, baseline in metres


def main(out: Path) -> None:
    clip = generate_clip(1_000_001, SceneOptions(height=64, width=96, frames=6))  # stands in for your frames
    model = StereoVideoModel.from_pretrained("bidastereo-compact", device="cpu")  # shipped: no download
    result = model.predict(clip.left, clip.right)  # [T, H, W, 3] uint8 RGB in; settings: the checkpoint's
    disparity = result.disparity  # [T, H, W] float32 tensor, pixels, >= 0
    depth = result.depth(FOCAL_PX, BASELINE_M)  # [T, H, W] metres, 0 where the disparity is 0
    for folder in (out / "disparity", out / "depth"):
        folder.mkdir(parents=True, exist_ok=True)
    for index in range(result.num_frames):
        write_npy_disparity(out / "disparity" / f"{index:04d}.npy", disparity[index].numpy(), overwrite=True)
        write_npy_disparity(out / "depth" / f"{index:04d}.npy", depth[index].numpy(), overwrite=True)
    write_rgb_png(out / "first_frame.png", colorize_disparity(disparity[0].numpy(), float(disparity.max())), overwrite=True)
    error = float(np.abs(disparity.numpy() - clip.disparity).mean())  # the clip knows its exact disparity
    print(f"{result.num_frames} frames at {result.frames_per_second:.1f} frames/s; mean error {error:.2f} px; "
          f"files in {out}")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp(prefix="bidastereo-embed-")))

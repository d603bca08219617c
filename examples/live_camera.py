"""A live camera loop with the push API: one stereo pair in, the disparities that became final out.

Run ``python examples/live_camera.py [DEVICE]``: with a camera index (a side-by-side stereo
camera, left | right in each frame) it reads that device; without one it writes a synthetic
side-by-side video and reads it as a camera would deliver it, frame by frame. ``lookahead=1``:
each frame's disparity comes back from the push of the frame after it, so its window has one
frame past it to align with; ``warm_iters=2``: a push continues the frames of the previous one
instead of refining its whole window again (docs/streaming.md).
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from bidastereo import StereoVideoModel
from bidastereo.io import VideoWriter
from bidastereo.training.synthetic import SceneOptions, generate_clip


def synthetic_camera(folder: Path, frames: int = 12) -> str:
    """A side-by-side video of a synthetic scene, 64x64 per view, 10 frames/s."""
    clip = generate_clip(7, SceneOptions(height=64, width=64, frames=frames))
    path = folder / "side_by_side.mp4"
    with VideoWriter(path, 10.0) as video:
        for left, right in zip(clip.left, clip.right):
            video.write(np.concatenate([left, right], axis=1))
    return str(path)


def main(device: int | str) -> None:
    model = StereoVideoModel.from_pretrained("bidastereo-compact", device="cpu")
    # Window 5 (the online default), the checkpoint's iterations; warm_iters=2: each push continues
    # the frames it shares with the previous one (about an offline frame's cost; docs/streaming.md).
    live = model.online(lookahead=1, warm_iters=2)
    camera = cv2.VideoCapture(device)
    pushed_at: dict[int, float] = {}
    try:
        while True:
            ok, frame = camera.read()  # BGR [H, 2W, 3]
            if not ok:
                break
            rgb = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
            half = rgb.shape[1] // 2
            pushed_at[live.frames_pushed] = time.perf_counter()
            for index, disparity in live.push(rgb[:, :half], rgb[:, half:]):  # [H, W] float32, pixels
                latency = time.perf_counter() - pushed_at.pop(index)
                median = float(disparity.median())
                print(f"frame {index:3d}: median disparity {median:6.2f} px, {latency * 1000:5.0f} ms after its push")
    finally:
        camera.release()
    for index, disparity in live.close():  # the frames still waiting for their lookahead
        print(f"frame {index:3d}: median disparity {float(disparity.median()):6.2f} px (at the end)")


if __name__ == "__main__":
    if len(sys.argv) > 1:
        main(int(sys.argv[1]) if sys.argv[1].isdigit() else sys.argv[1])
    else:
        with tempfile.TemporaryDirectory() as folder:
            main(synthetic_camera(Path(folder)))

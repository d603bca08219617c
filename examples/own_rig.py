"""Your own stereo rig: rectify with its calibration, check, predict, and get depth on your own pixels.

Run ``python examples/own_rig.py [OUT]``. It stands in for a real rig with a synthetic clip seen
by a right camera turned by a couple of degrees (so the pair is not rectified), writes that rig's
calibration as OpenCV's ``stereo_calib`` would, then does what you would do with your own
frames and calibration file: open them with ``calibration=``, check the pair, predict with the
packaged compact model, and turn the disparity into depth in metres on the left image's pixels.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

from bidastereo import StereoVideoModel
from bidastereo.geometry.calibration import StereoCalibration, write_calibration
from bidastereo.io import open_stereo, write_npy_disparity, write_rgb_png
from bidastereo.geometry.rectification_check import measure_rectification
from bidastereo.training.synthetic import SceneOptions, generate_clip

HEIGHT, WIDTH, BASELINE_M = 128, 160, 0.12


def make_rig(folder: Path) -> tuple[Path, np.ndarray]:
    """Frames of a rig whose right camera is turned by (2, -1, 0.5) degrees, its calibration file, and
    the true depth of the left frames (this stands in for your camera and your calibration)."""
    clip = generate_clip(2026, SceneOptions(height=HEIGHT, width=WIDTH, frames=4))
    camera = np.array([[WIDTH, 0.0, (WIDTH - 1) / 2], [0.0, WIDTH, (HEIGHT - 1) / 2], [0.0, 0.0, 1.0]])
    turn = cv2.Rodrigues(np.radians([2.0, -1.0, 0.5]))[0]  # right camera: x_right = turn @ x_rectified_right
    warp = camera @ turn @ np.linalg.inv(camera)  # what the turned camera sees of the rectified right view
    for side in ("left", "right"):
        (folder / side).mkdir(parents=True, exist_ok=True)
    for index, (left, right) in enumerate(zip(clip.left, clip.right)):
        write_rgb_png(folder / "left" / f"{index:04d}.png", left, overwrite=True)
        turned = cv2.warpPerspective(right, warp, (WIDTH, HEIGHT), borderMode=cv2.BORDER_REFLECT)
        write_rgb_png(folder / "right" / f"{index:04d}.png", turned, overwrite=True)
    calibration = StereoCalibration(  # T in metres: x_right = R @ x_left + T, the right camera 12 cm to the right
        camera, np.zeros(5), camera, np.zeros(5), turn, -turn @ np.array([BASELINE_M, 0.0, 0.0]),
        image_size=(HEIGHT, WIDTH), unit="m",
    )  # fmt: skip
    path = write_calibration(folder / "stereo.yml", calibration, overwrite=True)
    return path, WIDTH * BASELINE_M / clip.disparity  # depth = f B / d, metres


def main(out: Path) -> None:
    calibration_file, true_depth = make_rig(out / "rig")
    raw = open_stereo(out / "rig" / "left", out / "rig" / "right")  # your frames as they are
    print(f"as recorded: {measure_rectification(raw).summary()}")  # predict would stop here: not rectified
    frames = open_stereo(out / "rig" / "left", out / "rig" / "right", calibration=calibration_file)
    print(f"rectified:   {measure_rectification(frames).summary()}")
    model = StereoVideoModel.from_pretrained("bidastereo-compact", device="cpu")  # shipped: no download
    result = model.predict(frames)  # the rectified frames; disparity on the rectified grid
    depth = result.depth()  # [T, H, W] metres on the rectified grid: focal and baseline from the calibration
    on_left = frames.rectification.depth_on_left(result.disparity[0])  # [H, W] metres on your left pixels
    (out / "depth").mkdir(exist_ok=True)
    write_npy_disparity(out / "depth" / "0000.npy", on_left, overwrite=True)
    known = on_left > 0
    error = np.median(np.abs(on_left[known] - true_depth[0][known]) / true_depth[0][known])
    print(f"{result.num_frames} frames, depth {float(depth[depth > 0].min()):.2f} to {float(depth.max()):.2f} m; "
          f"on the left image's pixels: {known.mean():.0%} of them, median depth error {error:.1%}; files in {out}")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp(prefix="bidastereo-own-rig-")))

"""Run an exported BiDAStereo window with onnxruntime alone: no PyTorch, no bidastereo.

Export a graph first (minutes, once)::

    bidastereo export-onnx bidastereo-compact compact.onnx --frames 10 --size 256x320

then::

    python examples/onnx_window.py compact.onnx                  # a synthetic moving stereo clip
    python examples/onnx_window.py compact.onnx LEFT_DIR RIGHT_DIR  # the first frames of two folders

This script does by hand what ``StereoVideoModel.predict`` does around the graph for one window
(docs/export.md): pad the frames as the graph expects, compute the right view's optical flow
between consecutive frames with OpenCV's DIS and bring it to quarter resolution, feed the graph,
and crop its output. It needs numpy, opencv-python-headless and onnxruntime only.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import onnxruntime


def padding(height: int, width: int, multiple: int, minimum: int) -> tuple[int, int, int, int]:
    """(top, bottom, left, right): up to multiples of ``multiple``, at least ``minimum``, split as predict splits it."""

    def target(n: int) -> int:
        return max(-(-n // multiple) * multiple, -(-minimum // multiple) * multiple)

    pad_y, pad_x = target(height) - height, target(width) - width
    return pad_y // 2, pad_y - pad_y // 2, pad_x // 2, pad_x - pad_x // 2


def resize_align_corners(field: np.ndarray, height: int, width: int) -> np.ndarray:
    """Bilinear resize of ``[h, w, C]`` with the corners aligned (PyTorch's ``align_corners=True``)."""

    def axis(size: int, new: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        positions = np.linspace(0, size - 1, new) if new > 1 else np.zeros(1)
        low = np.clip(np.floor(positions).astype(int), 0, max(size - 2, 0))
        return low, np.minimum(low + 1, size - 1), (positions - low)

    y0, y1, wy = axis(field.shape[0], height)
    x0, x1, wx = axis(field.shape[1], width)
    wy, wx = wy[:, None, None], wx[None, :, None]
    top = field[y0][:, x0] * (1 - wx) + field[y0][:, x1] * wx
    bottom = field[y1][:, x0] * (1 - wx) + field[y1][:, x1] * wx
    return (top * (1 - wy) + bottom * wy).astype(np.float32)


def quarter_flows(right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """DIS flows of consecutive right frames ``[T, H, W, 3]`` -> forward, backward ``[T - 1, 2, H/4, W/4]``."""
    grey = [cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY) for frame in right]
    height, width = right.shape[1:3]
    forward, backward = [], []
    for previous, following in zip(grey[:-1], grey[1:]):
        for flows, (a, b) in ((forward, (following, previous)), (backward, (previous, following))):
            flow = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM).calc(a, b, None)
            quarter = 0.25 * resize_align_corners(flow, height // 4, width // 4)  # quarter-resolution pixels
            flows.append(quarter.transpose(2, 0, 1))
    return np.stack(forward).astype(np.float32), np.stack(backward).astype(np.float32)


def synthetic_clip(frames: int = 5, height: int = 96, width: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """A textured background 6 px away and a square 12 px away, moving right: uint8 ``[T, H, W, 3]``."""
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.integers(0, 256, (height, width + 64, 3), dtype=np.uint8), (3, 3), 0)
    patch = cv2.GaussianBlur(rng.integers(0, 256, (32, 32, 3), dtype=np.uint8), (3, 3), 0)
    left, right = [], []
    for t in range(frames):
        for views, disparity in ((left, 0), (right, 1)):
            view = texture[:, 32 + 6 * disparity : 32 + 6 * disparity + width].copy()
            x = 40 + 2 * t - 12 * disparity
            view[32:64, x : x + 32] = patch
            views.append(view)
    return np.stack(left), np.stack(right)


def read_folder(folder: Path, frames: int) -> np.ndarray:
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))[:frames]
    if len(paths) < 3:
        raise SystemExit(f"{folder}: needs at least 3 frames (.png/.jpg)")
    return np.stack([cv2.cvtColor(cv2.imread(str(p), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB) for p in paths])


def main() -> None:
    if len(sys.argv) not in (2, 4):
        raise SystemExit(__doc__)
    session = onnxruntime.InferenceSession(sys.argv[1], providers=["CPUExecutionProvider"])
    metadata = json.loads(session.get_modelmeta().custom_metadata_map["bidastereo"])
    config = metadata["config"]
    frames = metadata["frames"]
    if len(sys.argv) == 4:
        left, right = read_folder(Path(sys.argv[2]), frames), read_folder(Path(sys.argv[3]), frames)
    else:
        left, right = synthetic_clip(max(frames if not metadata["dynamic_frames"] else 5, metadata["min_frames"]))
    height, width = left.shape[1:3]
    top, bottom, pad_left, pad_right = padding(height, width, config["pad_multiple"], config["min_padded_size"])

    def padded(video: np.ndarray) -> np.ndarray:
        return np.stack([cv2.copyMakeBorder(f, top, bottom, pad_left, pad_right, cv2.BORDER_REPLICATE) for f in video])

    left, right = padded(left), padded(right)
    forward, backward = quarter_flows(right)
    count, padded_height, padded_width = left.shape[:3]
    coarsest = config["stereo"]["scales"][0]
    state_shape = (count, config["stereo"]["motion_state_dim"], padded_height // coarsest, padded_width // coarsest)
    inputs = {
        "left": left.transpose(0, 3, 1, 2).astype(np.float32),
        "right": right.transpose(0, 3, 1, 2).astype(np.float32),
        "flow_forward": forward,
        "flow_backward": backward,
        "motion_state": np.zeros(state_shape, np.float32),  # nothing carried: every frame starts from the learned state
        "carried": np.zeros(count, np.float32),
    }
    disparity, motion_state = session.run(["disparity", "motion_state_out"], inputs)
    disparity = disparity[:, top : padded_height - bottom, pad_left : padded_width - pad_right]
    print(f"graph: {metadata['iters']} iterations, bidastereo {metadata['bidastereo_version']}, {count} frames of {height}x{width}")
    for t, frame in enumerate(disparity):
        print(f"frame {t}: disparity median {np.median(frame):.2f} px, range {frame.min():.2f}-{frame.max():.2f} px")
    print(f"motion state for a next window: {motion_state.shape}; ran with onnxruntime only")


if __name__ == "__main__":
    main()

"""Example of a user flow backend: optical flows computed elsewhere, read from ``.npy`` files.

Use it when the flows of a video were computed beforehand (by another network, or once for
many runs). The folder holds, for each consecutive pair ``(n, n + 1)`` of the video:

* ``backward_{n:06d}.npy``: the flow ``f`` of frame n -> n+1, ``R[n](x) ~ R[n+1](x + f)``;
* ``forward_{n:06d}.npy``: the flow of frame n+1 -> n, ``R[n+1](x) ~ R[n](x + f)``;

each a float ``[h, w, 2]`` array in full-resolution pixels, ``(x, y)`` order, at the video's
own (unpadded) size. The backend pads them as the model pads frames (replicate padding split
``pad // 2`` before and the rest after, spec section 7) and brings them to the contract's
units (``bidastereo.flow.base``): ``0.25 * interp(f, (H // 4, W // 4))``, bilinear with
``align_corners=True``, exactly as the built-in RAFT backend does.

Run ``python examples/precomputed_flow_backend.py`` for a demo on synthetic files.
"""

from __future__ import annotations

import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from bidastereo.errors import InputError, ShapeError
from bidastereo.flow.base import FlowBackend, check_flow_output


class PrecomputedFlow(FlowBackend):
    """Reads the flows of each requested pair from ``folder``, named by the pair's first frame.

    ``frame_ids`` (the frames' indices in the video) give each pair's global index ``n``;
    without them the chunk is taken to start at frame 0. Missing files raise
    ``FileNotFoundError`` naming the file.
    """

    name = "precomputed"

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)

    def compute(
        self, frames: Tensor, pairs: Sequence[int], *, frame_ids: Sequence[int] | None = None
    ) -> tuple[Tensor, Tensor]:
        """Return ``(forward, backward)`` flows of the pairs ``(i, i + 1)`` for ``i`` in ``pairs``."""
        num_frames, _, height, width = frames.shape
        ids = list(range(num_frames)) if frame_ids is None else [int(frame_id) for frame_id in frame_ids]
        if len(ids) != num_frames:
            raise InputError(f"frame_ids has {len(ids)} entries for {num_frames} frames")
        forward_flows: list[Tensor] = []
        backward_flows: list[Tensor] = []
        for i in pairs:
            if not 0 <= i < num_frames - 1:
                raise InputError(f"pair index {i} is outside [0, {num_frames - 1}) for {num_frames} frames")
            if ids[i + 1] == ids[i]:  # schedule="official" may repeat the last frame: no motion
                forward_flows.append(torch.zeros(2, height, width))
                backward_flows.append(torch.zeros(2, height, width))
                continue
            if ids[i + 1] != ids[i] + 1:
                raise InputError(
                    f"frames {ids[i]} and {ids[i + 1]} are not consecutive in the video; "
                    "precomputed flows exist only for consecutive frames"
                )
            forward_flows.append(self._load(f"forward_{ids[i]:06d}.npy", height, width))
            backward_flows.append(self._load(f"backward_{ids[i]:06d}.npy", height, width))
        if not pairs:
            empty = torch.empty(0, 2, height // 4, width // 4, dtype=torch.float32, device=frames.device)
            return empty, empty.clone()
        full_resolution = torch.stack(forward_flows + backward_flows).to(frames.device)
        quarter = 0.25 * F.interpolate(
            full_resolution, size=(height // 4, width // 4), mode="bilinear", align_corners=True
        )
        return quarter[: len(pairs)].contiguous(), quarter[len(pairs) :].contiguous()

    def _load(self, file_name: str, height: int, width: int) -> Tensor:
        """One ``[h, w, 2]`` flow file as a ``[2, height, width]`` float32 tensor, replicate-padded."""
        path = self.folder / file_name
        if not path.is_file():
            raise FileNotFoundError(f"precomputed flow file '{path}' does not exist")
        flow = np.load(path, allow_pickle=False)
        if flow.ndim != 3 or flow.shape[2] != 2 or flow.shape[0] > height or flow.shape[1] > width:
            raise ShapeError(
                f"'{path}' holds an array of shape {flow.shape}; expected [h, w, 2] with "
                f"h <= {height} and w <= {width} (the padded frame size)"
            )
        pad_height, pad_width = height - flow.shape[0], width - flow.shape[1]
        padding = (pad_width // 2, pad_width - pad_width // 2, pad_height // 2, pad_height - pad_height // 2)
        channels_first = torch.from_numpy(flow.astype(np.float32)).permute(2, 0, 1)
        return F.pad(channels_first[None], padding, mode="replicate")[0]


def _demo() -> None:
    """Write constant synthetic flows for pairs 10..12, read them back for a 4-frame chunk."""
    video_height, video_width = 90, 120  # padded to 96 x 128 by the model
    frames = torch.rand(4, 3, 96, 128) * 255
    frame_ids = [10, 11, 12, 13]
    with tempfile.TemporaryDirectory() as folder:
        for n in frame_ids[:-1]:
            motion = np.array([n - 10 + 1.0, -0.5], dtype=np.float32)  # frame n+1 = frame n moved by it
            backward = np.broadcast_to(motion, (video_height, video_width, 2))
            np.save(Path(folder) / f"backward_{n:06d}.npy", backward)
            np.save(Path(folder) / f"forward_{n:06d}.npy", -backward)
        backend = PrecomputedFlow(folder)
        forward, backward = check_flow_output(
            backend, backend.compute(frames, [2, 0], frame_ids=frame_ids), 2, 96, 128, frames.device
        )
        print(f"forward {tuple(forward.shape)}, backward {tuple(backward.shape)} (pairs 12 and 10)")
        for pair, flow in zip((12, 10), backward):
            print(f"pair ({pair}, {pair + 1}): mean backward flow at 1/4 resolution {flow.mean(dim=(1, 2)).tolist()}")
        try:
            backend.compute(frames, [0], frame_ids=[20, 21, 22, 23])
        except FileNotFoundError as error:
            print(f"a missing pair is reported: {error}")


if __name__ == "__main__":
    _demo()

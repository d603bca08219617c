"""The paper's flow backend: RAFT on the right view, as the released checkpoints were trained.

All ``2 (T - 1)`` flows of a chunk are computed in batches of pairs sized to the memory free;
every frame is encoded once (both directions of a pair share it, and with ``frame_ids`` so do
consecutive calls), and the correlation volume of ``b -> a`` is the transpose of that of
``a -> b``, copied only once the pyramid of ``a -> b`` is gone.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence

import torch
from torch import Tensor

from ..errors import InputError, ShapeError
from ..memory import FREE_MEMORY_SHARE, available_memory, raft_pairs_that_fit
from ..network.raft import RAFT, CorrelationPyramid, EncodedFrames
from ..ops import owned, resize, resize_flow
from ..typing import Images, QuarterFlows
from .base import FlowBackend


class RAFTFlow(FlowBackend):
    """RAFT flows brought to 1/4 resolution (``0.25 * interp(f, (H/4, W/4))``, spec section 1).

    ``pairs_per_batch`` bounds how many pairs are refined together (each pair is two flows):
    larger is faster on a GPU for small frames and costs ``8 (H W / 64)^2`` bytes a pair for the
    correlation volumes (:func:`bidastereo.memory.raft_batch_bytes`), so a batch holds fewer when
    more would not fit in ``max_memory`` bytes (default: 80% of what the device has free at the
    call, :func:`bidastereo.memory.available_memory`). ``cached_frames`` is how many frame
    encodings are kept between calls, under their ``frame_ids``; an entry is reused only for the
    same pixels, so one backend can serve several interleaved videos. ``scale`` < 1 runs RAFT on
    frames resized by that factor (sides rounded to multiples of 8, at least 128 px or the
    frame's side) for speed: ``scale=0.5`` costs about a quarter of the time (and a sixteenth of
    the volumes' memory), and the flows lose detail (docs/precision.md).
    """

    name = "raft"

    def __init__(
        self,
        network: RAFT,
        *,
        pairs_per_batch: int = 4,
        max_memory: int | None = None,
        cached_frames: int = 2,
        scale: float = 1.0,
    ) -> None:
        if pairs_per_batch < 1:
            raise InputError(f"pairs_per_batch must be at least 1, got {pairs_per_batch}")
        if max_memory is not None and max_memory < 1:
            raise InputError(f"max_memory must be a positive number of bytes, got {max_memory}")
        if not 0 < scale <= 1:
            raise InputError(f"scale must be in (0, 1], got {scale}")
        self.network = network.eval()
        self.scale = scale
        self.pairs_per_batch = pairs_per_batch
        self.max_memory = max_memory
        self.cached_frames = cached_frames
        self._encodings: OrderedDict[int, tuple[Tensor, EncodedFrames]] = OrderedDict()  # id -> (image, encoding)
        #: Frames encoded so far (for tests and profiling: shows that caching works).
        self.frames_encoded = 0

    def to(self, device: torch.device | str) -> RAFTFlow:
        self.network.to(device)
        self.reset()
        return self

    def reset(self) -> None:
        self._encodings.clear()

    @torch.inference_mode()
    def compute(
        self, frames: Images, pairs: Sequence[int], *, frame_ids: Sequence[int] | None = None
    ) -> tuple[QuarterFlows, QuarterFlows]:
        height, width = frames.shape[-2:]
        config = self.network.config
        minimum = config.upsample_rate * 2 ** (config.corr_levels - 1)  # the coarsest level keeps a pixel
        if min(height, width) < minimum:
            raise ShapeError(
                f"RAFT flow needs frames of at least {minimum}x{minimum} pixels for its {config.corr_levels}-level "
                f"correlation pyramid, got {height}x{width} (the model pads frames to config.min_padded_size)"
            )
        size = (height // 4, width // 4)
        if not pairs:
            empty = frames.new_zeros((0, 2, *size))
            return empty, empty.clone()
        encoded = self._encode(frames, sorted({i for p in pairs for i in (p, p + 1)}), frame_ids)
        per_batch = self._pairs_that_fit(encoded[pairs[0]].features, frames.device)
        forward, backward = [], []
        for start in range(0, len(pairs), per_batch):
            batch = pairs[start : start + per_batch]
            first = _stack([encoded[i] for i in batch])
            second = _stack([encoded[i + 1] for i in batch])
            volume = CorrelationPyramid.volume(first.features, second.features)  # first -> second
            flows = self.network.refine(first, self.network.pyramid(volume))
            backward.append(_to_quarter_grid(flows, size))  # RAFT(R[i], R[i+1])
            # second -> first: the same dot products, transposed; copied now that the first pyramid is gone.
            pyramid = self.network.pyramid(volume.permute(0, 3, 4, 1, 2))
            del volume  # the transposed copy replaces it
            forward.append(_to_quarter_grid(self.network.refine(second, pyramid), size))  # RAFT(R[i+1], R[i])
            del pyramid  # before the next batch's volume
        return torch.cat(forward).float(), torch.cat(backward).float()

    def _pairs_that_fit(self, features: Tensor, device: torch.device) -> int:
        """Pairs per batch: ``pairs_per_batch``, or fewer where their volumes would not fit."""
        budget = self.max_memory
        if budget is None:
            free = available_memory(device)
            budget = None if free is None else int(FREE_MEMORY_SHARE * free)
        rate = self.network.config.upsample_rate
        height, width = rate * features.shape[-2], rate * features.shape[-1]
        return raft_pairs_that_fit(height, width, budget, most=self.pairs_per_batch, config=self.network.config)

    def _encode(self, frames: Tensor, needed: list[int], frame_ids: Sequence[int] | None) -> dict[int, EncodedFrames]:
        """Encodings of the needed frame positions, from the cache where ``frame_ids`` allow."""
        found: dict[int, EncodedFrames] = {}
        missing = []
        for position in needed:
            cached = self._encodings.get(frame_ids[position]) if frame_ids is not None else None
            if cached is not None and torch.equal(cached[0], frames[position]):
                found[position] = cached[1]
            else:
                missing.append(position)
        for start in range(0, len(missing), 2 * self.pairs_per_batch):
            chunk = missing[start : start + 2 * self.pairs_per_batch]
            batch = self.network.encode(self._resized(frames[chunk]))
            self.frames_encoded += len(chunk)
            for offset, position in enumerate(chunk):
                found[position] = _select(batch, offset)
        if frame_ids is not None:
            for position in needed:
                self._encodings[frame_ids[position]] = (frames[position], found[position])
                self._encodings.move_to_end(frame_ids[position])
            while len(self._encodings) > self.cached_frames:
                self._encodings.popitem(last=False)
            for key, (image, encoding) in self._encodings.items():  # slices would keep whole batches alive
                parts = (encoding.features, encoding.hidden, encoding.context)
                self._encodings[key] = (owned(image), EncodedFrames(*map(owned, parts)))
        return found

    def _resized(self, frames: Tensor) -> Tensor:
        """``frames`` at the size RAFT runs at (themselves for ``scale=1``)."""
        if self.scale == 1:
            return frames

        def side(length: int) -> int:
            return max(min(length, 128), 8 * round(length * self.scale / 8))

        return resize(frames, (side(frames.shape[-2]), side(frames.shape[-1])))


def _to_quarter_grid(flows: Tensor, size: tuple[int, int]) -> Tensor:
    """Flows of RAFT's grid resized to ``size`` (1/4 of the padded frame), values rescaled per axis."""
    scale_x, scale_y = size[1] / flows.shape[-1], size[0] / flows.shape[-2]
    if scale_x == scale_y:
        return resize_flow(flows, size, scale_x)
    return resize(flows, size) * torch.tensor([scale_x, scale_y], dtype=flows.dtype, device=flows.device).view(1, 2, 1, 1)


def _select(batch: EncodedFrames, index: int) -> EncodedFrames:
    return EncodedFrames(*(t[index : index + 1] for t in (batch.features, batch.hidden, batch.context)))


def _stack(items: Sequence[EncodedFrames]) -> EncodedFrames:
    return EncodedFrames(*(torch.cat(parts) for parts in zip(*((e.features, e.hidden, e.context) for e in items))))

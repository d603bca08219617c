"""Memory the flow and stereo stages need, computed from the shapes, and the memory a device has
free (docs/gpu.md holds the table these functions give).

RAFT's all-pairs correlation grows with the square of the frame's pixels, so at high
resolutions it decides how many pairs :class:`~bidastereo.flow.RAFTFlow` can refine together:
:func:`raft_pairs_that_fit` is that choice. The stereo network's window grows with frames times
pixels; :func:`stereo_window_bytes` estimates it, for choosing a window.
"""

from __future__ import annotations

import torch

from .config import BiDAStereoConfig, RAFTConfig

#: Bytes per element of each precision's reduced tensors (features, hidden states).
ELEMENT_BYTES = {"fp32": 4, "bf16": 2, "fp16": 2}
#: Of the memory a device reports free, the share a RAFT batch is sized to use.
FREE_MEMORY_SHARE = 0.8


def raft_batch_bytes(height: int, width: int, pairs: int, config: RAFTConfig | None = None) -> int:
    """Peak bytes of one :class:`~bidastereo.flow.RAFTFlow` batch of ``pairs`` pairs (both
    directions) on frames of ``height x width`` (the size RAFT runs at).

    The correlation volume of ``n = (H/8)(W/8)`` pixels against ``n`` is ``n^2`` float32 values per
    pair whatever the precision (its pyramid is sampled at float32 coordinates); a batch holds it
    and its transposed copy (the other direction) for a moment, so ``8 n^2`` bytes a pair. The
    rest is the convex upsampling's largest tensors (``36 r^2 n`` float32 values a pair, ``r = 8``).
    """
    config = config or RAFTConfig()
    rate = config.upsample_rate
    pixels = (height // rate) * (width // rate)
    return pairs * 4 * (2 * pixels * pixels + 36 * rate * rate * pixels)


def raft_pairs_that_fit(
    height: int, width: int, budget: int | None, *, most: int = 4, config: RAFTConfig | None = None
) -> int:
    """How many pairs (at most ``most``, at least 1) a RAFT batch can hold within ``budget`` bytes
    (``None``: no limit)."""
    if budget is None:
        return most
    return max(1, min(most, budget // raft_batch_bytes(height, width, 1, config)))


def stereo_window_bytes(
    height: int, width: int, frames: int, precision: str = "fp32", config: BiDAStereoConfig | None = None
) -> int:
    """Estimated peak bytes of the tensors the stereo network allocates refining one window of
    ``frames`` padded frames of ``height x width`` (features included; RAFT's flows, which come
    and go before, are not).

    Per frame and pixel of the 1/4 grid, the 1/4 stage holds the left and right features, the
    hidden state and context and their pools at 1/8 and 1/16 (``C`` channels each, in the
    precision's type) and the right bank (the right features and their two aligned neighbours,
    ``3 C`` float32) at 1/4, 1/8 and 1/16; on top of them come its largest working tensors:
    the sampled bank and the correlation's copies, or the update block's (the GRU's inputs and
    gates, the upsampling mask, the motion encoder's outputs), whichever is larger.

    bf16 is counted as GPUs and CPUs with bf16 arithmetic run it. On a CPU without it, bf16's
    convolutions take float32 kernels (docs/precision.md) and hold float32 copies of their
    operands while they run: measured 1.44x this estimate (compact network, 128x160, 5 frames).
    """
    config = config or BiDAStereoConfig()
    stereo = config.stereo
    channels = stereo.encoder.output_dim
    element = ELEMENT_BYTES[precision]
    coarser = 1 / 4 + 1 / 16  # the 1/8 and 1/16 copies, per pixel of the 1/4 grid
    features = 2 * channels * element + channels * element * (1 + 2 * coarser)
    bank = 3 * channels * 4 * (1 + coarser)
    sampling = 3 * channels * 4 + 2 * channels * 4
    gru_input = stereo.hidden_dim + stereo.context_dim + stereo.motion_dim
    update_channels = (
        3 * gru_input - stereo.hidden_dim  # the GRU's two concatenated inputs, and the context with the motion
        + 9 * stereo.upsample_rate**2  # the convex-upsampling mask
        + 2 * (stereo.motion_dim + stereo.motion_state_dim)  # the motion encoder's output, this iteration's and the last
        + 8 * stereo.hidden_dim  # gates, candidates and the states they blend
    )
    pixels = frames * (height // 4) * (width // 4)
    return int(pixels * (features + bank + max(sampling, update_channels * element)))


def available_memory(device: torch.device) -> int | None:
    """Bytes ``device`` can still allocate, as its driver or the OS says (``None``: unknown).

    CUDA: free memory plus what PyTorch's caching allocator holds unused; MPS: the recommended
    working set less what is allocated; CPU: ``MemAvailable`` of ``/proc/meminfo`` (Linux).
    """
    if device.type == "cuda":
        free, _ = torch.cuda.mem_get_info(device)
        return free + torch.cuda.memory_reserved(device) - torch.cuda.memory_allocated(device)
    if device.type == "mps":
        return max(0, torch.mps.recommended_max_memory() - torch.mps.driver_allocated_memory())
    if device.type == "cpu":
        try:
            with open("/proc/meminfo") as meminfo:
                for line in meminfo:
                    if line.startswith("MemAvailable:"):
                        return int(line.split()[1]) * 1024
        except OSError:
            return None
    return None

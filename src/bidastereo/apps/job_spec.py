"""What a prediction job is: the input, the output folder, the checkpoint and the settings of
one ``bidastereo predict`` run (:class:`PredictionJob`, frozen), and what running it did
(:class:`PredictionReport`). :mod:`bidastereo.jobs` runs them.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from ..geometry.calibration import calibration_paths
from .outputs import OutputOptions

__all__ = ["ExistingOutputs", "NetworkSettings", "PredictionJob", "PredictionReport"]

#: What to do with outputs that exist: refuse them (before any work), replace them, or finish the run.
ExistingOutputs = Literal["refuse", "overwrite", "resume"]


@dataclass(frozen=True)
class NetworkSettings:
    """How the network runs; ``None``: the checkpoint's recommendation, else the library's default
    (:func:`bidastereo.model.resolve_settings`). See :meth:`StereoVideoModel.predict` for each."""

    iters: int | None = None
    window: int | None = None
    overlap: int | None = None
    schedule: str | None = None
    carry_state: bool | None = None
    flow: str | None = None  # a registered backend name; None: the checkpoint's (raft for the authors')
    precision: str = "fp32"
    device: str | None = None  # None: CUDA, else MPS, else the CPU
    lookahead: int | None = None  # the "online" schedule's only (None there: settings.DEFAULT_LOOKAHEAD)
    warm_iters: int | None = None  # the "online" schedule's only (None there: settings.DEFAULT_WARM_ITERS)
    engine: str = "pytorch"  # or "onnxruntime" (bidastereo.export.engine)


@dataclass(frozen=True)
class PredictionJob:
    """One ``bidastereo predict`` run: two frame folders, two videos, or ``right=None`` and a
    side-by-side video, into the folder ``out``.

    ``checkpoint``: a weights file or a registered name. ``resize``: the network's ``(H, W)``
    (outputs are written at the input size). ``frames``: only the files of these frames (a
    ``range`` of step 1) are written, the network running on as few frames around them as
    exactness needs. ``threads``: ``torch.set_num_threads`` for the run, restored after it (``None``
    leaves it as it is, which for a fresh process is every core). The same
    job with the same thread count gives the same bits in any process; float sums with another
    count may differ in the last bits.

    Rectification (``docs/calibration.md``): ``calibration``, a calibration file or a pair of them,
    rectifies the input on the fly (``alpha``: OpenCV's free scaling), and depth and point clouds
    then take the focal length and baseline from it and come on the original left image's pixels
    and camera frame; ``auto_rectify`` estimates a rectification from the frames instead (no depth:
    it is relative only). ``check_rectification``: stop before any work on input (after
    rectifying) that is not rectified or looks swapped (:mod:`bidastereo.rectification_check`).
    """

    left: Path | str  # paths may be given as strings; the job holds them as Paths
    right: Path | str | None
    out: Path | str
    checkpoint: str | os.PathLike[str]  # held as a string
    outputs: OutputOptions = field(default_factory=OutputOptions)
    network: NetworkSettings = field(default_factory=NetworkSettings)
    resize: tuple[int, int] | None = None
    existing: ExistingOutputs = "refuse"
    frames: range | None = None
    threads: int | None = None
    calibration: tuple[Path | str, ...] | Path | str = ()  # a file or a pair; held as a tuple of Paths
    auto_rectify: bool = False
    alpha: float = 0.0
    check_rectification: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "calibration", calibration_paths(self.calibration) if self.calibration else ())
        object.__setattr__(self, "left", Path(self.left))
        object.__setattr__(self, "right", None if self.right is None else Path(self.right))
        object.__setattr__(self, "out", Path(self.out))
        object.__setattr__(self, "checkpoint", os.fspath(self.checkpoint))
        if self.resize is not None:
            object.__setattr__(self, "resize", tuple(self.resize))


@dataclass(frozen=True)
class PredictionReport:
    """What :func:`run_prediction` did: ``frames_computed`` by the network (a resumed run's
    lead-in included), ``frames_written`` (frames whose files were written or kept),
    ``files_written`` and ``files_kept`` (existing ones), ``start`` (the first frame the network
    ran on), ``seconds``; ``complete``: every output existed and nothing was computed;
    ``frames_warmed_up``: the frames before ``start`` of a restart's warm-up windows, which only
    the encoder and the flow ran on; ``threads``: torch's CPU threads during the run (0 when
    nothing was computed), which decide how float sums are split."""

    frames_computed: int
    frames_written: int
    files_written: int
    files_kept: int
    start: int
    seconds: float
    complete: bool = False
    frames_warmed_up: int = 0
    threads: int = 0

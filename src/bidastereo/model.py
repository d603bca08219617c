"""``StereoVideoModel``: the front door. Load a checkpoint, predict disparity for stereo videos.

Example::

    model = StereoVideoModel.from_pretrained("bidastereo-sf-dr")   # or a path to a .pth/.safetensors
    result = model.predict(left, right)                            # [T, 3, H, W] / [T, H, W, 3] RGB
    result.disparity                                               # [T, H, W] float32, pixels

Settings a call leaves ``None`` take the checkpoint's recommendation (checkpoints trained by
this library carry one, see :func:`bidastereo.weights.save_trained_weights`), else the
defaults of :data:`DEFAULT_SETTINGS`; :func:`resolve_settings` is that rule (both live in
:mod:`bidastereo.settings`, which :mod:`bidastereo.weights` reads too, and are re-exported here).
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from .config import BiDAStereoConfig
from .errors import CheckpointError, InputError
from .flow import FlowBackend, create_flow_backend
from .hub import resolve_checkpoint
from .inference.inputs import known_length, stereo_pairs
from .inference.window_engine import WindowEngine, make_engine
from .io.frames import RectifiedStereo
from .network import RAFT, BiDAStereoNet
from .inference.online import OnlineStream, run_online
from .inference.plan import InferencePlan
from .ops import Padding
from .precision import check_precision, resolve_precision
from .geometry.rectification import RectifiedGeometry
from .inference.schedule import Schedule
from .inference.settings import DEFAULT_SETTINGS, check_settings, resolve_settings
from .inference.streaming import WindowOptions, run_schedule
from .typing import Disparity, DisparityVideo, FramePairs, Video
from .weights import (
    RAFT_PREFIX,
    TrainedMetadata,
    load_into,
    read_checkpoint_with_metadata,
    recommended_problems,
    save_trained_weights,
)

if TYPE_CHECKING:
    from .adaptation import AdaptOptions

__all__ = [
    "DEFAULT_SETTINGS",
    "DisparityResult",
    "InferencePlan",
    "ProgressCallback",
    "StereoVideoModel",
    "check_settings",
    "default_device",
    "resolve_device",
    "resolve_settings",
]

logger = logging.getLogger(__name__)

ProgressCallback = Callable[[int, "int | None"], None]
#: Steps of :meth:`StereoVideoModel.adapt` given neither steps nor minutes.
DEFAULT_ADAPT_STEPS = 200
#: Refinement iterations of an adaptation when neither the options nor the checkpoint give them.
DEFAULT_ADAPT_ITERS = 8

@dataclass(frozen=True)
class DisparityResult:
    """What :meth:`StereoVideoModel.predict` returns."""

    disparity: DisparityVideo  # float32 CPU, positive disparities in pixels of the input frames
    settings: Mapping[str, object]  # iters, window, overlap, carry_state, schedule, flow, precision, allow_tf32, device
    elapsed_seconds: float
    geometry: RectifiedGeometry | None = None  # the rectified camera of a calibrated input (RectifiedStereo)
    num_frames: int = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "num_frames", int(self.disparity.shape[0]))

    @property
    def frames_per_second(self) -> float:
        return self.num_frames / self.elapsed_seconds if self.elapsed_seconds > 0 else float("inf")

    def depth(self, focal_px: float | None = None, baseline: float | None = None) -> DisparityVideo:
        """Depth ``focal_px * baseline / disparity`` in the unit of ``baseline``; 0 where disparity is 0.

        Without arguments, :attr:`geometry` (the input was a calibrated ``RectifiedStereo``) gives the
        rectified focal length, the baseline (in the calibration's unit) and Middlebury's ``doffs``
        (``depth = f B / (d + doffs)``). Depth is on the rectified grid, as the disparity;
        ``reader.rectification.depth_on_left`` puts a frame on the original left image's pixels.
        """
        from .io import disparity_to_depth

        if focal_px is not None or baseline is not None:
            if focal_px is None or baseline is None:
                raise InputError("depth() takes both focal_px and baseline, or neither (with a calibrated input)")
            return disparity_to_depth(self.disparity, focal_px, baseline)
        if self.geometry is None:
            raise InputError(
                "depth() needs focal_px and baseline: the input had no calibration (predict a reader opened with "
                "open_stereo(..., calibration=...) to take them from it)"
            )
        known = self.disparity > 0
        shifted = torch.where(known, self.disparity + self.geometry.doffs, torch.zeros_like(self.disparity))
        return disparity_to_depth(shifted, self.geometry.focal_px, self.geometry.baseline)


def _mps_available() -> bool:
    return getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available()


def default_device() -> torch.device:
    """CUDA if available, else Apple's MPS, else the CPU."""
    if torch.cuda.is_available():
        return torch.device("cuda")
    if _mps_available():
        return torch.device("mps")
    return torch.device("cpu")


def resolve_device(device: torch.device | str | None) -> torch.device:
    """``device`` checked against this PyTorch installation (``None``: :func:`default_device`)."""
    if device is None:
        return default_device()
    try:
        resolved = torch.device(device)
    except (RuntimeError, TypeError):
        raise InputError(f"unknown device {device!r}; use 'cpu', 'cuda', 'cuda:1' or 'mps'") from None
    if resolved.type == "cuda":
        if not torch.cuda.is_available():
            raise InputError(f"device {str(resolved)!r}: CUDA is not available in this PyTorch installation")
        if resolved.index is not None and resolved.index >= torch.cuda.device_count():
            raise InputError(f"device {str(resolved)!r}: only {torch.cuda.device_count()} CUDA devices are visible")
    elif resolved.type == "mps":
        if not _mps_available():
            raise InputError(f"device {str(resolved)!r}: Apple's MPS is not available in this PyTorch installation")
    elif resolved.type != "cpu":
        raise InputError(f"device {str(resolved)!r} is not supported; use 'cpu', 'cuda' or 'mps'")
    return resolved


class StereoVideoModel:
    """BiDAStereo with a flow backend, on one device; runs on videos of any length.

    Build it with :meth:`from_pretrained` (a checkpoint path or a registered name) or
    :meth:`from_state_dict`. It holds no per-video state: one model serves many streams.
    ``raft=None`` (a checkpoint without RAFT weights) needs another flow backend than ``"raft"``.
    ``recommended``: inference settings that :meth:`predict` and :meth:`stream` use where the
    call gives none (keys among ``iters``, ``window``, ``overlap``, ``carry_state``,
    ``schedule``); ``metadata``: what the checkpoint says about itself. Both are ``{}`` for the
    authors' checkpoints.
    """

    def __init__(
        self,
        network: BiDAStereoNet,
        raft: RAFT | None = None,
        *,
        flow: str | FlowBackend = "raft",
        device: torch.device | str | None = None,
        recommended: Mapping[str, object] | None = None,
        metadata: Mapping[str, object] | None = None,
        engine: str | WindowEngine = "pytorch",
    ) -> None:
        problems = recommended_problems(recommended or {})
        if problems:
            raise InputError("invalid recommended settings: " + "; ".join(problems))
        self.recommended: dict[str, object] = dict(recommended or {})
        self.metadata: dict[str, object] = dict(metadata or {})
        self.device = resolve_device(device)
        self.network = network.to(self.device).eval()
        self.raft = raft.to(self.device).eval() if raft is not None else None
        self.flow = self._flow_backend(flow)
        self._engine = make_engine(engine, self.network, self.device)
        self.engine: str = "pytorch" if self._engine is None else self._engine.name  # what runs the windows

    @property
    def config(self) -> BiDAStereoConfig:
        return self.network.config

    # ----------------------------------------------------------------------------- loading
    @classmethod
    def from_state_dict(
        cls,
        state: Mapping[str, Tensor],
        *,
        config: BiDAStereoConfig | None = None,
        flow: str | FlowBackend = "raft",
        device: torch.device | str | None = None,
        source: str = "state dict",
        engine: str = "pytorch",
    ) -> StereoVideoModel:
        """Build the networks for ``config`` and load ``state`` (authors' key layout) strictly."""
        config = config or BiDAStereoConfig()
        network, raft = BiDAStereoNet(config), RAFT(config.raft)
        load_into({"raft": raft, "stereo": network}, state, source)
        return cls(network, raft, flow=flow, device=device, engine=engine)

    @classmethod
    def from_pretrained(
        cls,
        name_or_path: str | os.PathLike[str],
        *,
        flow: str | FlowBackend | None = None,
        device: torch.device | str | None = None,
        config: BiDAStereoConfig | None = None,
        progress: bool = False,
        engine: str = "pytorch",
    ) -> StereoVideoModel:
        """Load a checkpoint file (``.pth``, ``.pt``, ``.safetensors``) or a registered name.

        ``bidastereo-compact`` ships in the package (no network); the authors' names
        (``bidastereo-sf``, ``bidastereo-sf-dr``; see :mod:`bidastereo.hub`) are downloaded once
        into the cache directory (``$BIDASTEREO_CACHE``) and checked before use.

        A checkpoint trained by this library (:func:`bidastereo.weights.save_trained_weights`)
        brings its own config (a different ``config`` given here is a ``CheckpointError``), its
        flow backend (the default of ``flow``), its recommended settings and its metadata, and
        has no RAFT. Any other checkpoint is the authors' layout: ``config`` defaults to
        ``BiDAStereoConfig()`` and ``flow`` to ``"raft"``.

        ``engine``: what runs each window's stereo network: ``"pytorch"`` (default) or
        ``"onnxruntime"`` (the ``[onnx]`` extra; CPU, fp32): the network is exported to ONNX once
        per number of iterations, into the cache folder, and onnxruntime runs the windows of
        every schedule; the flow stays in PyTorch or OpenCV (:mod:`bidastereo.engines`, docs/export.md).
        """
        built: dict[tuple[BiDAStereoConfig, bool], tuple[BiDAStereoNet, RAFT | None]] = {}
        loaded: tuple[BiDAStereoNet, RAFT | None, TrainedMetadata | None] | None = None  # the file last loaded

        def load(path: os.PathLike[str]) -> None:
            # The hub's check of a downloaded or cached file is the load itself: read once, build once.
            nonlocal loaded
            loaded = None
            source = f"checkpoint {str(path)!r}"
            state, trained = read_checkpoint_with_metadata(path)
            if trained is None:
                wanted, with_raft = config or BiDAStereoConfig(), True
            else:
                if config is not None and config != trained.config:
                    raise CheckpointError(
                        f"{source} holds a network of another configuration than the config given "
                        f"({_config_differences(trained.config, config)}); leave config=None to use the file's"
                    )
                wanted, with_raft = trained.config, any(key.startswith(RAFT_PREFIX) for key in state)
            if (wanted, with_raft) not in built:
                built[wanted, with_raft] = BiDAStereoNet(wanted), RAFT(wanted.raft) if with_raft else None
            network, raft = built[wanted, with_raft]
            load_into({"stereo": network} | ({"raft": raft} if raft is not None else {}), state, source)
            loaded = network, raft, trained

        path = resolve_checkpoint(name_or_path, validate=load, progress=progress)
        if loaded is None:  # a path given by the user is not checked by the hub
            load(path)
        network, raft, trained = loaded
        if trained is None:
            return cls(network, raft, flow="raft" if flow is None else flow, device=device, engine=engine)
        return cls(
            network,
            raft,
            flow=trained.flow if flow is None else flow,
            device=device,
            recommended=trained.recommended,
            metadata=trained.metadata,
            engine=engine,
        )

    def _flow_backend(self, flow: str | FlowBackend) -> FlowBackend:
        if isinstance(flow, FlowBackend):
            return flow.to(self.device)
        if isinstance(flow, str):
            if flow == "raft" and self.raft is None:
                raise InputError(
                    "this checkpoint has no RAFT weights (raft.model.*), so flow='raft' cannot run; "
                    "use flow='dis' or your own FlowBackend"
                )
            return create_flow_backend(flow, raft=self.raft, device=self.device).to(self.device)
        raise InputError(f"flow must be a backend name or a FlowBackend instance, got {type(flow).__name__}")

    # ----------------------------------------------------------------------------- inference
    def stream(
        self,
        left: Video | FramePairs,
        right: Video | None = None,
        *,
        iters: int | None = None,
        window: int | None = None,
        overlap: int | None = None,
        carry_state: bool | None = None,
        schedule: str | None = None,
        flow: str | FlowBackend | None = None,
        precision: str = "fp32",
        allow_tf32: bool = False,
        progress: bool | ProgressCallback | None = None,
        motion_states: Mapping[int, Mapping[int, Tensor]] | None = None,
        on_motion_states: Callable[[int, Mapping[int, Tensor]], None] | None = None,
        refine_from: int = 0,
        lookahead: int | None = None,
        warm_iters: int | None = None,
        plan: InferencePlan | None = None,
    ) -> Iterator[tuple[int, Disparity]]:
        """Yield ``(frame index, disparity [H, W])`` in order, each as soon as it is final.

        ``left``/``right``: tensors or arrays ``[T, 3, H, W]`` / ``[T, H, W, 3]``, or iterables of
        ``[3, H, W]`` / ``[H, W, 3]`` frames (read lazily), uint8 or float RGB in ``[0, 255]``;
        or ``right=None`` and ``left`` an iterable of ``(left, right)`` pairs (a
        :mod:`bidastereo.io` reader).
        Holds about one window of frames, so the input may be unbounded. Outputs lag the input
        by up to ``schedule.latency`` frames (bidirectional alignment needs future frames).
        Settings are checked before any frame is read; see :meth:`predict` for their meaning
        and defaults (those left ``None`` take the checkpoint's recommendation).

        With ``carry_state``, ``on_motion_states(start, states)`` is called before each window
        that starts from carried motion states, with its first frame and ``{frame: [1, state,
        h/16, w/16] tensor}``; ``motion_states`` gives such states by a window's first frame,
        and they replace the carried ones when that window runs. Together they restart a
        carrying run exactly in its middle (:func:`bidastereo.jobs.run_prediction` does).
        Windows that start before frame ``refine_from`` only compute the features and flows
        the later windows reuse, and yield nothing (the warm-up windows of such a restart); the
        first window after them yields from its first frame on, as a video's first window does.
        ``schedule="online"`` (with ``lookahead`` and ``warm_iters``) is the engine of :meth:`online`
        over the input, and takes none of those three. ``plan``: see :meth:`predict`.
        """
        plan, options, backend = self._settings(
            plan, iters, window, overlap, carry_state, schedule, flow, precision, allow_tf32, lookahead, warm_iters
        )
        if isinstance(refine_from, bool) or not isinstance(refine_from, int) or refine_from < 0:
            raise InputError(f"refine_from must be a frame index (an integer >= 0), got {refine_from!r}")
        if plan.schedule.name == "online" and (motion_states is not None or on_motion_states is not None or refine_from):
            raise InputError(
                "motion_states, on_motion_states and refine_from restart 'stream' runs; the 'online' schedule takes none"
            )
        return self._stream(
            left, right, plan.schedule, options, backend, progress, motion_states, on_motion_states, refine_from
        )

    def _stream(
        self,
        left: Video | FramePairs,
        right: Video | None,
        plan: Schedule,
        options: WindowOptions,
        backend: FlowBackend,
        progress: bool | ProgressCallback | None,
        motion_states: Mapping[int, Mapping[int, Tensor]] | None = None,
        on_motion_states: Callable[[int, Mapping[int, Tensor]], None] | None = None,
        refine_from: int = 0,
    ) -> Iterator[tuple[int, Disparity]]:
        pairs = stereo_pairs(left, right)
        total = known_length(left)
        report = progress_reporter(progress, total)
        minimum = self.config.min_padded_size
        multiple = self.config.pad_multiple

        def padding_for(height: int, width: int) -> Padding:
            return Padding.for_size(height, width, multiple, minimum)

        if plan.name == "online":
            outputs = run_online(pairs, plan, self.network, backend, self.device, options)
        else:
            outputs = run_schedule(
                pairs, plan, self.network, backend, self.device, options, padding_for, motion_states,
                on_motion_states, refine_from,
            )  # fmt: skip
        try:
            for done, (index, disparity) in enumerate(outputs, start=1):
                yield index, disparity
                report(done)
        finally:
            report(None)

    def predict(
        self,
        left: Video | FramePairs,
        right: Video | None = None,
        *,
        iters: int | None = None,
        window: int | None = None,
        overlap: int | None = None,
        carry_state: bool | None = None,
        schedule: str | None = None,
        flow: str | FlowBackend | None = None,
        precision: str = "fp32",
        allow_tf32: bool = False,
        progress: bool | ProgressCallback | None = None,
        lookahead: int | None = None,
        warm_iters: int | None = None,
        plan: InferencePlan | None = None,
    ) -> DisparityResult:
        """Disparity of every frame of a stereo video, ``result.disparity`` ``[T, H, W]``.

        Each of ``iters``, ``window``, ``overlap``, ``carry_state`` and ``schedule`` left ``None``
        takes the checkpoint's recommendation (:attr:`recommended`, where valid with the other
        settings; see :func:`resolve_settings`), else the default below. ``result.settings``
        reports the values used.

        * ``iters``: refinement iterations at the cascade's finest scale (1/4 for the released
          networks, 1/8 for ``BiDAStereoConfig.fast()``), half as many at each coarser one (even,
          >= 2; default 20).
        * ``window``: frames processed jointly (default 20). ``overlap``: frames consecutive
          windows share (``"stream"`` only; default ``max(1, window // 5)``).
        * ``carry_state``: start shared frames from the previous window's motion state
          (``"stream"`` only; default off, as the checkpoints were trained: docs/streaming.md).
        * ``schedule``: ``"stream"`` (overlapping windows, shared work; the default),
          ``"official"`` (the authors' windowing exactly, ``window`` being their ``kernel_size``) or
          ``"online"`` (a window ending at every frame, as :meth:`online` runs it).
        * ``lookahead``: ``"online"`` only: frames a frame waits for (default 1; 0 is causal).
          ``"online"``'s ``window`` defaults to 5, not the checkpoint's (docs/streaming.md measures both).
        * ``warm_iters``: ``"online"`` only: ``k > 0`` continues the frames a push shares with the
          previous one with ``k`` finest-scale iterations instead of refining the window from the
          start; ``0`` refines every window through the whole cascade (default 0; docs/streaming.md).
        * ``flow``: a backend name or instance for this call (default: the model's).
        * ``precision``: ``"fp32"`` (the exact function, default), ``"bf16"`` (CPU and CUDA; 2.1x
          the frames/s of fp32 measured on an AMD EPYC with AVX-512 BF16 and no AMX, a gain that
          depends on the CPU) or ``"fp16"`` (CUDA, MPS): the convolutions and
          correlation products run in that type, coordinates and accumulators in float32, and
          the output is float32 either way (docs/precision.md).
        * ``allow_tf32``: with fp32 on CUDA, let cuDNN and cuBLAS compute in TF32 (PyTorch's own
          settings then apply: TF32 convolutions by default). Off by default, so that fp32 is the
          exact function there too (docs/gpu.md); no effect on other devices and precisions.
        * ``progress``: ``True`` for a tqdm bar, or a callable ``(frames_done, total_or_None)``.
        * ``plan``: an :class:`~bidastereo.inference.plan.InferencePlan` that holds every setting but
          ``allow_tf32``, resolved and checked once (as a job does); none of the others may be given
          with it.
        """
        plan, options, backend = self._settings(
            plan, iters, window, overlap, carry_state, schedule, flow, precision, allow_tf32, lookahead, warm_iters
        )
        start = time.perf_counter()
        frames = [disparity for _, disparity in self._stream(left, right, plan.schedule, options, backend, progress)]
        elapsed = time.perf_counter() - start
        settings = plan.record() | {
            "flow": backend.name, "precision": options.precision, "allow_tf32": options.allow_tf32, "device": str(self.device),
        }  # fmt: skip
        geometry = left.geometry if isinstance(left, RectifiedStereo) and right is None else None
        return DisparityResult(torch.stack(frames), settings, elapsed, geometry)

    def online(
        self,
        *,
        lookahead: int | None = None,
        window: int | None = None,
        iters: int | None = None,
        carry_state: bool | None = None,
        flow: str | FlowBackend | None = None,
        precision: str = "fp32",
        allow_tf32: bool = False,
        warm_iters: int | None = None,
        plan: InferencePlan | None = None,
    ) -> OnlineStream:
        """A live stream: ``push(left, right)`` one pair at a time, each returning the
        ``(index, disparity)`` that became final with it; ``close()`` returns the rest.

        Frame ``t``'s disparity comes back from the push of frame ``t + lookahead`` (default 1:
        from the next push; ``0``: from its own push, the causal case); a push costs one encoder
        pass, one flow pair and the refinement of the window of ``window`` frames (default 5)
        ending at the new frame (docs/streaming.md measured both defaults); with ``warm_iters=k > 0``
        the refinement instead continues the frames shared with the previous push for ``k``
        iterations at the finest scale, the new frame starting from its predecessor's state. The
        other settings are :meth:`predict`'s; those left ``None`` take the checkpoint's
        recommendation where it applies to this schedule (``iters``), else the defaults; ``plan``
        (:meth:`predict`'s) must have the ``"online"`` schedule. Settings are checked here, frames as
        they are pushed.
        """
        plan, options, backend = self._settings(
            plan, iters, window, None, carry_state, None if plan is not None else "online", flow, precision, allow_tf32,
            lookahead, warm_iters,
        )  # fmt: skip
        if plan.schedule.name != "online":
            raise InputError(f"online() runs the 'online' schedule; this plan's is {plan.schedule.name!r}")
        return OnlineStream(plan.schedule, self.network, backend, self.device, options)

    # ----------------------------------------------------------------------------- adaptation
    def adapt(
        self,
        left: Video | FramePairs,
        right: Video | None = None,
        *,
        steps: int | None = None,
        minutes: float | None = None,
        crop: tuple[int, int] | None = None,
        progress: bool | ProgressCallback | None = None,
        options: AdaptOptions | None = None,
        folder: str | os.PathLike[str] | None = None,
    ) -> StereoVideoModel:
        """A new model fine-tuned on unlabeled stereo frames; this one is left as it is.

        ``left``/``right``: anything :meth:`predict` takes (a calibrated, rectified reader
        included); the first ``options.max_frames`` frames are read. The losses need no ground
        truth: photometric reconstruction, OpenCV SGBM's confident disparities, edge-aware
        smoothness, temporal consistency along the flow and an anchor to this model's own output,
        weighed by ``options`` (:class:`bidastereo.adaptation.AdaptOptions`; docs/adaptation.md).
        ``steps`` (default 200 when ``minutes`` is not given either) or ``minutes`` of training
        end it; ``crop`` ``(height, width)`` overrides ``options.crop``. ``folder``: the run folder
        (checkpoints, log), resumed exactly when it holds this run; ``None``: a temporary one.
        ``progress``: ``True`` for a bar, or a callable ``(steps_done, total_or_None)``.

        The new model keeps this one's flow backend, device and recommended settings, runs on the
        PyTorch engine, and records the run in ``metadata["adaptation"]``: the base network's
        hash, the footage's hash and size (never its frames), the options and the losses over
        time. The same footage, options, seed and threads give the same weights.
        """
        from .adaptation import AdaptOptions, adapt_network, prepare_footage  # training's modules: imported when used

        options = options or AdaptOptions()
        if crop is not None:
            options = replace(options, crop=crop)
        for name, value, kind in (("steps", steps, int), ("minutes", minutes, (int, float))):
            if value is not None and (isinstance(value, bool) or not isinstance(value, kind) or not 0 < value < float("inf")):
                raise InputError(f"{name} must be a positive number, got {value!r}")
        if steps is None and minutes is None:
            steps = DEFAULT_ADAPT_STEPS
        iters = options.iters or self.recommended.get("iters") or DEFAULT_ADAPT_ITERS
        recipe = self.metadata.get("recipe")
        trained_size = (recipe["height"], recipe["width"]) if isinstance(recipe, dict) and {"height", "width"} <= recipe.keys() else None

        def anchor(left_views, right_views) -> Tensor:
            return self.predict(left_views, right_views, iters=iters).disparity

        footage = prepare_footage(stereo_pairs(left, right), anchor, options, training_size=trained_size)
        report = progress_reporter(progress, steps, unit="step", description="adapting")
        try:
            adapted = adapt_network(
                self.network, self.flow, footage, options, iters=iters, steps=steps, minutes=minutes, folder=folder,
                device=self.device, on_step=lambda record: report(record["step"]),
            )  # fmt: skip
        finally:
            report(None)
        logger.info("adapted for %d steps in %.0f s of training", adapted.card["steps"], adapted.seconds)
        card = adapted.card | ({"earlier_adaptation": self.metadata["adaptation"]} if "adaptation" in self.metadata else {})
        metadata = {**self.metadata, "adaptation": card}
        return StereoVideoModel(
            adapted.network, self.raft, flow=self.flow, device=self.device, recommended=self.recommended, metadata=metadata
        )

    def save(self, path: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
        """Write the stereo network as fp16 ``.safetensors`` with this model's flow backend name,
        recommended settings and metadata (an adaptation's card included), atomically; an
        existing file is refused unless ``overwrite``. :meth:`from_pretrained` loads it.

        The file holds no RAFT, so a model whose flow is ``"raft"`` cannot be saved: adapt or
        build it with another backend (``flow="dis"``).
        """
        return save_trained_weights(
            path, self.network, flow=self.flow.name, recommended=self.recommended, metadata=self.metadata,
            overwrite=overwrite,
        )  # fmt: skip

    def _settings(
        self,
        plan: InferencePlan | None,
        iters: int | None,
        window: int | None,
        overlap: int | None,
        carry_state: bool | None,
        schedule: str | None,
        flow: str | FlowBackend | None,
        precision: str,
        allow_tf32: bool = False,
        lookahead: int | None = None,
        warm_iters: int | None = None,
    ) -> tuple[InferencePlan, WindowOptions, FlowBackend]:
        """A call's plan (``plan`` as it is, or the settings given resolved against the checkpoint's
        recommendation), then what this model's device and engine allow, all before any work.

        One clear error for the first bad setting."""
        if plan is None:
            plan = InferencePlan.resolve(
                self.recommended, iters=iters, window=window, overlap=overlap, carry_state=carry_state,
                schedule=schedule, lookahead=lookahead, warm_iters=warm_iters, precision=precision, engine=self.engine,
            )  # fmt: skip
            backend = self.flow if flow is None else self._flow_backend(flow)
        else:
            if not isinstance(plan, InferencePlan):
                raise InputError(f"plan must be a bidastereo.inference.plan.InferencePlan, got a {type(plan).__name__}")
            given = [
                name
                for name, value in (
                    ("iters", iters), ("window", window), ("overlap", overlap), ("carry_state", carry_state),
                    ("schedule", schedule), ("flow", flow), ("lookahead", lookahead), ("warm_iters", warm_iters),
                )
                if value is not None
            ] + (["precision"] if precision != "fp32" else [])  # fmt: skip
            if given:
                raise InputError(f"plan= holds every setting; {', '.join(given)} cannot be given with it")
            if plan.engine != self.engine:
                raise InputError(f"the plan is for engine={plan.engine!r}, but this model runs engine={self.engine!r}")
            backend = self.flow if plan.flow in (None, self.flow.name) else self._flow_backend(plan.flow)
        precision = plan.precision
        if self._engine is not None and precision == "auto":
            precision = "fp32"  # the graph's only precision
        precision = resolve_precision(precision, self.device)
        check_precision(precision, self.device)
        if self._engine is not None and precision != "fp32":
            raise InputError(f"engine={self.engine!r} runs the fp32 graph; precision {precision!r} needs engine='pytorch'")
        options = WindowOptions(
            plan.iters, share_between_windows=plan.schedule.name != "official", carry_state=plan.carry_state,
            precision=precision, allow_tf32=bool(allow_tf32), engine=self._engine,
        )  # fmt: skip
        return plan, options, backend


def _config_differences(found: BiDAStereoConfig, given: BiDAStereoConfig, limit: int = 4) -> str:
    """``"stereo.hidden_dim: 64 in the file, 128 given; ..."``: where two configs differ."""

    def flat(data: Mapping[str, object], prefix: str = "") -> dict[str, object]:
        items: dict[str, object] = {}
        for key, value in data.items():
            if isinstance(value, Mapping):
                items |= flat(value, f"{prefix}{key}.")
            else:
                items[prefix + key] = value
        return items

    ours, theirs = flat(found.to_dict()), flat(given.to_dict())
    different = [key for key in ours if ours[key] != theirs.get(key)]
    shown = "; ".join(f"{key}: {ours[key]!r} in the file, {theirs.get(key)!r} given" for key in different[:limit])
    return shown + (f"; and {len(different) - limit} more" if len(different) > limit else "")


def progress_reporter(
    progress: bool | ProgressCallback | None, total: int | None, *, unit: str = "frame", description: str = "disparity"
) -> Callable[[int | None], None]:
    """A function called with the frames (or steps) done so far, and with None once at the end."""
    if progress is None or progress is False:
        return lambda done: None
    if progress is True:
        from tqdm.auto import tqdm

        bar = tqdm(total=total, unit=unit, desc=description)

        def update(done: int | None) -> None:
            if done is None:
                bar.close()
            else:
                bar.update(done - bar.n)

        return update
    if callable(progress):
        return lambda done: None if done is None else progress(done, total)
    raise InputError(f"progress must be True, False, None or a callable, got {type(progress).__name__}")

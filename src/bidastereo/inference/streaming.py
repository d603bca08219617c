"""Running the network over a video window by window, in bounded memory (docs/streaming.md).

The engine follows a :class:`~bidastereo.schedule.Schedule` online: it reads frames lazily,
runs each window, and emits every frame's disparity as soon as it is final. With the
``"stream"`` schedule, features and flows of the frames two windows share are computed once,
and the motion hidden state can be carried into the next window; with ``"official"`` every
window is independent, as in the authors' procedure.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from ..flow.base import FlowBackend, check_flow_output
from ..network import BiDAStereoNet, RefinementState
from ..ops import Padding, owned
from ..precision import arithmetic
from .schedule import Schedule, Window
from .window_engine import WindowEngine


@dataclass(frozen=True)
class WindowOptions:
    """How the engine runs the network (validated by the model before any work)."""

    iters: int
    share_between_windows: bool  # reuse features and flows of shared frames (stream schedule)
    carry_state: bool  # start shared frames from the previous window's motion state
    precision: str = "fp32"  # arithmetic of the networks (bidastereo.precision); outputs are float32
    allow_tf32: bool = False  # fp32 on CUDA: let cuDNN and cuBLAS use TF32 (not the exact function)
    frames_per_batch: int = 8  # frames encoded together by the feature network
    engine: WindowEngine | None = None  # runs each window's network instead of PyTorch (bidastereo.export.engine)


#: ``(first frame of a window, {frame: motion state [1, state, h16, w16]})``: the states a window starts from.
MotionStateCallback = Callable[[int, Mapping[int, Tensor]], None]


class WindowRunner:
    """Runs one window at a time, keeping the caches that the next window can reuse."""

    def __init__(
        self,
        network: BiDAStereoNet,
        flow: FlowBackend,
        device: torch.device,
        padding: Padding,
        options: WindowOptions,
        motion_states: Mapping[int, Mapping[int, Tensor]] | None = None,
        on_motion_states: MotionStateCallback | None = None,
    ) -> None:
        self.network, self.flow, self.device = network, flow, device
        self.padding, self.options = padding, options
        self.motion_states = dict(motion_states or {})  # window start -> {frame: state}, replacing the carried ones
        self.on_motion_states = on_motion_states
        self.images: dict[int, tuple[Tensor, Tensor]] = {}  # frame -> padded (left, right), CPU
        self.features: dict[int, tuple[Tensor, Tensor]] = {}  # frame -> (left, right) [1, C, h4, w4]
        self.flows: dict[tuple[int, int], tuple[Tensor, Tensor]] = {}  # (frame, next frame) -> (forward, backward)
        self.states: dict[int, Tensor] = {}  # frame -> motion state at the end of 1/16 [1, state, h16, w16]
        self.refined: dict[int, RefinementState] = {}  # frame -> where its finest-scale iterations ended (warm starts)

    def add_frame(self, index: int, left: Tensor, right: Tensor) -> None:
        self.images[index] = (self.padding.pad(left), self.padding.pad(right))

    def forget_before(self, frame: int | None) -> None:
        """Drop everything about frames before ``frame`` (``None``: everything); what is kept is
        copied out of the window's batches, which would otherwise stay alive for its sake."""
        for cache in (self.images, self.features, self.states, self.refined):
            for key in [k for k in cache if frame is None or k < frame]:
                del cache[key]
        for key in [k for k in self.flows if frame is None or k[0] < frame]:
            del self.flows[key]
        if frame is None:
            self.flow.reset()
        for cache in (self.features, self.flows):
            for key, pair in cache.items():
                cache[key] = (owned(pair[0]), owned(pair[1]))
        for key, state in self.states.items():
            self.states[key] = owned(state)
        for key, refined in self.refined.items():
            self.refined[key] = RefinementState(*(owned(x) for x in (refined.flow, refined.hidden, refined.motion_state)))

    @torch.inference_mode()
    def run(
        self, window: Window, *, refine: bool = True, positions: range | None = None, warm_iters: int | None = None
    ) -> Tensor | None:
        """The window's disparities ``[len(window), H, W]`` (float32, CPU, cropped), or those at
        ``positions`` only; with ``refine=False`` only the features and flows the next window
        reuses, in the batches a full run computes them in, and ``None``.

        With ``warm_iters``, a window whose frames but the last all ended a run before continues
        them for that many iterations (:meth:`warm_start`); any other runs the whole cascade and
        keeps where each frame ended, for the next."""
        if refine and warm_iters and self._can_continue(window.frames):
            return self.warm_start(window, warm_iters, positions)
        output = self._run(window, refine=refine, keep_refined=bool(warm_iters))
        return output if output is None or positions is None else output[positions.start : positions.stop]

    def _can_continue(self, frames: tuple[int, ...]) -> bool:
        return len(frames) > 1 and frames[-1] not in self.refined and all(f in self.refined for f in frames[:-1])

    def warm_start(self, window: Window, iters: int, positions: range | None = None) -> Tensor:
        """A push's window from where the last one left it (docs/streaming.md): the frames it shares
        with it continue, the new last frame starts from its predecessor's state brought onto it
        along the flow, and all run ``iters`` iterations at the finest scale together; only
        the outputs at ``positions`` (default: all) are upsampled."""
        frames = window.frames
        positions = range(len(frames)) if positions is None else positions
        with arithmetic(self.options.precision, self.device, allow_tf32=self.options.allow_tf32):
            self._encode([f for f in frames if f not in self.features])
            forward, backward = self._pair_flows(frames)
            left = torch.cat([self.features[f][0] for f in frames])
            right = torch.cat([self.features[f][1] for f in frames])
            new = self.network.start_next_frame(self.refined[frames[-2]], self.features[frames[-1]][0], forward[-1:])
            start = RefinementState.cat([*(self.refined[f] for f in frames[:-1]), new])
            ended = self.network.continue_refinement(left, right, forward, backward, len(frames), iters, start)
            for position, frame in enumerate(frames):
                self.refined[frame] = ended[position : position + 1]
            return self.outputs([frames[p] for p in positions])

    @torch.inference_mode()
    def outputs(self, frames: list[int]) -> Tensor:
        """The disparities ``[len(frames), H, W]`` of frames from where their last run left them (warm starts)."""
        with arithmetic(self.options.precision, self.device, allow_tf32=self.options.allow_tf32):
            flow = self.network.upsample(RefinementState.cat([self.refined[f] for f in frames]), self._refinement_images(frames))
        return self.padding.crop(flow[:, 0].abs()).to("cpu", torch.float32)

    def _refinement_images(self, frames: Sequence[int]) -> tuple[Tensor, Tensor] | None:
        """The padded left and right frames ``[n, 3, H, W]`` the edge refinement sees; ``None`` without one."""
        if self.network.refinement is None:
            return None
        return tuple(torch.stack([self.images[f][side] for f in frames]).to(self.device) for side in (0, 1))

    def _run(self, window: Window, *, refine: bool, keep_refined: bool = False) -> Tensor | None:
        frames = window.frames
        if not self.options.share_between_windows:
            self.features.clear()
            self.flows.clear()
            self.flow.reset()
        graph = self._graph(frames)
        with arithmetic(self.options.precision, self.device, allow_tf32=self.options.allow_tf32):
            if graph is None:  # the exported graph encodes its frames itself
                self._encode([f for f in dict.fromkeys(frames) if f not in self.features])
            forward, backward = self._pair_flows(frames)
            if not refine:
                return None
            if graph is not None:
                disparity, states = self._run_graph(graph, frames, forward, backward)
            else:
                left = torch.cat([self.features[f][0] for f in frames])
                right = torch.cat([self.features[f][1] for f in frames])
                carried = self._carried_states(frames)
                initial_state = None
                if carried:
                    fresh = self.network.initial_motion_state(1, *self._state_size(left.shape[-2:]))
                    initial_state = torch.cat([carried.get(f, fresh) for f in frames])
                images = self._refinement_images(frames)
                output = self.network.refine(
                    left, right, forward, backward, len(frames), self.options.iters, initial_motion_state=initial_state,
                    images=images,
                )
                disparity, states = output.x_flow[:, 0].abs(), output.coarsest_motion_state
                if keep_refined:
                    for position, frame in enumerate(frames):
                        self.refined[frame] = output.finest[position : position + 1]
        if self.options.carry_state:
            for position, frame in enumerate(frames):
                self.states[frame] = states[position : position + 1]
        return self.padding.crop(disparity).to("cpu", torch.float32)

    def _graph(self, frames: tuple[int, ...]):
        """The engine's window graph when it runs this window, else ``None`` (PyTorch runs it)."""
        engine = self.options.engine
        if engine is None:
            return None
        graph = engine.window(self.options.iters)
        return graph if graph.accepts(len(frames), *self.images[frames[0]][0].shape[-2:]) else None

    def _run_graph(self, graph, frames: tuple[int, ...], forward: Tensor, backward: Tensor) -> tuple[Tensor, Tensor]:
        """The window through the exported graph: padded disparity ``[T, H, W]`` and motion states."""
        left = torch.stack([self.images[f][0] for f in frames])
        right = torch.stack([self.images[f][1] for f in frames])
        height, width = self._state_size((left.shape[-2] // 4, left.shape[-1] // 4))
        zeros = torch.zeros(1, self.network.config.stereo.motion_state_dim, height, width)
        carried = self._carried_states(frames)
        state = torch.cat([carried.get(f, zeros).to("cpu") for f in frames])
        mask = torch.tensor([float(f in carried) for f in frames])
        disparity, states = graph(left, right, forward, backward, state, mask)
        return disparity, states.to(self.device)

    def _state_size(self, quarter: torch.Size | tuple[int, int]) -> tuple[int, int]:
        """The coarsest scale's size for features of ``quarter`` (1/4 resolution)."""
        pool = self.network.config.stereo.scales[0] // 4
        return quarter[0] // pool, quarter[1] // pool

    def _encode(self, frames: list[int]) -> None:
        batch = self.options.frames_per_batch
        for start in range(0, len(frames), batch):
            chunk = frames[start : start + batch]
            images = torch.stack([self.images[f][side] for side in (0, 1) for f in chunk]).to(self.device)
            features = self.network.encode(images)
            for offset, frame in enumerate(chunk):
                self.features[frame] = (features[offset : offset + 1], features[len(chunk) + offset : len(chunk) + offset + 1])

    def _pair_flows(self, frames: tuple[int, ...]) -> tuple[Tensor, Tensor]:
        keys = list(zip(frames[:-1], frames[1:]))
        todo = [p for p, key in enumerate(keys) if key not in self.flows]
        if todo:
            first = todo[0]
            right = torch.stack([self.images[f][1] for f in frames[first:]]).to(self.device)
            result = self.flow.compute(right, [p - first for p in todo], frame_ids=list(frames[first:]))
            forward, backward = check_flow_output(self.flow, result, len(todo), *right.shape[-2:], self.device)
            for offset, position in enumerate(todo):
                self.flows[keys[position]] = (forward[offset : offset + 1], backward[offset : offset + 1])
        if not keys:
            height, width = self.features[frames[0]][0].shape[-2:]
            empty = torch.zeros((0, 2, height, width), device=self.device)
            return empty, empty
        return (torch.cat([self.flows[k][0] for k in keys]), torch.cat([self.flows[k][1] for k in keys]))

    def _carried_states(self, frames: tuple[int, ...]) -> dict[int, Tensor]:
        """``{frame: carried motion state}`` for the window's frames that have one (none without ``carry_state``)."""
        if not self.options.carry_state:
            return {}
        for frame, state in self.motion_states.pop(frames[0], {}).items():
            self.states[frame] = state.to(self.device)
        carried = {f: self.states[f] for f in dict.fromkeys(frames) if f in self.states}
        if carried and self.on_motion_states is not None:
            self.on_motion_states(frames[0], carried)
        return carried


def run_schedule(
    pairs: Iterator[tuple[Tensor, Tensor]],
    schedule: Schedule,
    network: BiDAStereoNet,
    flow: FlowBackend,
    device: torch.device,
    options: WindowOptions,
    padding_for: Callable[[int, int], Padding],
    motion_states: Mapping[int, Mapping[int, Tensor]] | None = None,
    on_motion_states: MotionStateCallback | None = None,
    refine_from: int = 0,
) -> Iterator[tuple[int, Tensor]]:
    """Yield ``(frame index, disparity [H, W])`` in order, each as soon as it is final.

    ``pairs`` yields checked ``(left, right)`` float32 ``[3, H, W]`` frames; ``padding_for``
    gives the padding for the frames' size. Holds the frames of about one window at a time.
    With ``carry_state``: ``on_motion_states(start, states)`` is called before each window
    that starts from carried states, with the window's first frame and ``{frame: state}``;
    ``motion_states`` maps a window's first frame to such states, which replace the carried
    ones when that window runs (an exact restart of a run from its stored states).
    Windows that start before frame ``refine_from`` only compute the features and flows that
    later windows reuse, and emit nothing; the first window after them emits from its first
    frame on, as the first window of a video does. That is the warm-up of a run that restarts a
    video in its middle (:mod:`bidastereo.jobs`): it costs the encoder and the flow, not the
    refinement.
    """
    flow.reset()  # nothing of an earlier (perhaps abandoned) stream carries over
    runner: WindowRunner | None = None
    read, total = 0, None
    index, previous, previous_output = 0, None, None
    after_warmup = False  # whether `previous` follows warm-up windows, which emitted nothing
    while True:
        while total is None and read < schedule.frames_required(index):
            pair = next(pairs, None)
            if pair is None:
                total = read
                break
            if runner is None:
                runner = WindowRunner(
                    network, flow, device, padding_for(*pair[0].shape[-2:]), options, motion_states, on_motion_states
                )
            runner.add_frame(read, *pair)
            read += 1
        current = schedule.window(index, total)
        if previous is not None:
            emitted = schedule.emitted(previous, current, total)
            for position in range(0 if after_warmup else emitted.start, emitted.stop):
                yield previous.frames[position], previous_output[position]
        if current is None:
            runner.forget_before(None)
            return
        runner.forget_before(current.start)
        if current.start < refine_from:
            runner.run(current, refine=False)
            previous, after_warmup = None, True
        else:
            after_warmup = after_warmup and previous is None
            previous, previous_output = current, runner.run(current)
        index += 1

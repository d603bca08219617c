"""Live use: stereo pairs pushed one at a time, each frame's disparity returned once it is final.

:class:`OnlineStream` (what :meth:`bidastereo.StereoVideoModel.online` returns) runs the
``"online"`` schedule (:class:`~bidastereo.schedule.OnlineSchedule`): every push encodes the new
pair, computes the flow of one new frame pair, and refines the window that ends at the new frame,
reusing the features, flows and (with ``carry_state``) motion states of the frames it shares with
the previous window (:class:`bidastereo.inference.streaming.WindowRunner` keeps them). Frame ``t``'s
disparity comes back from the push of frame ``t + lookahead`` at the latest (docs/streaming.md). It holds one
window of frames and the last window's output, however many frames are pushed.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import torch
from torch import Tensor

from ..errors import InputError, ShapeError
from ..flow.base import FlowBackend
from .inputs import checked_frame
from ..network import BiDAStereoNet
from ..ops import Padding, owned
from .schedule import OnlineSchedule, Window
from .streaming import WindowOptions, WindowRunner
from ..typing import Disparity, Frame

__all__ = ["OnlineStream", "run_online"]


class OnlineStream:
    """Push ``(left, right)`` pairs, get back the ``(index, disparity [H, W])`` that became final.

    Build it with :meth:`bidastereo.StereoVideoModel.online`. Frames are ``[3, H, W]`` or
    ``[H, W, 3]`` RGB in ``[0, 255]``, uint8 or float, all of the first frame's size and dtype; a
    frame that is not gets an :class:`~bidastereo.errors.InputError` (or ``ShapeError``) and
    changes nothing, so the stream goes on with the next good frame. Indices count the pairs
    pushed, from 0. :meth:`close` returns the frames still waiting for their lookahead.
    """

    def __init__(
        self,
        schedule: OnlineSchedule,
        network: BiDAStereoNet,
        flow: FlowBackend,
        device: torch.device,
        options: WindowOptions,
    ) -> None:
        self.schedule = schedule
        self._network, self._flow, self._device, self._options = network, flow, device, options
        self._runner: WindowRunner | None = None
        self._first: tuple[torch.Size, str] | None = None  # the first frame's (3, H, W) and dtype
        self._last: tuple[Window, Tensor | None] | None = None  # the newest window run and its output (None: warm)
        self.frames_pushed = 0
        self._next_emitted = 0  # the first frame not returned yet
        self.closed = False
        flow.reset()  # nothing of an earlier (perhaps abandoned) stream carries over

    @property
    def lookahead(self) -> int:
        """Frames a frame waits for: its disparity comes back at most this many pushes later."""
        return self.schedule.lookahead

    @property
    def window(self) -> int:
        """Frames refined together, the newest one last."""
        return self.schedule.window_size

    @property
    def latency(self) -> int:
        """Frames pushed after a frame before its disparity comes back: ``min(lookahead, window - 1)``."""
        return self.schedule.latency

    def push(self, left: Frame, right: Frame) -> list[tuple[int, Disparity]]:
        """Add the next stereo pair; the frames that became final with it (with ``lookahead=0``: this one)."""
        if self.closed:
            raise InputError("this online stream is closed; start another with model.online()")
        index = self.frames_pushed
        left_frame, right_frame = self._checked(left, right, index)
        if self._runner is None:
            config = self._network.config
            padding = Padding.for_size(*left_frame.shape[-2:], config.pad_multiple, config.min_padded_size)
            self._runner = WindowRunner(self._network, self._flow, self._device, padding, self._options)
        self._runner.add_frame(index, left_frame, right_frame)
        self.frames_pushed += 1
        schedule = self.schedule
        if index < schedule.first_end:  # no frame's output comes from a window ending here
            self._runner.run(Window(-1, tuple(range(index + 1))), refine=False)  # its features and flow
            return []
        window = schedule.window(index - schedule.first_end, None)
        final = schedule.emitted(window, schedule.window(window.index + 1, None), None)
        stop = window.start + final.stop  # the frames before it are final now
        warm_iters = schedule.warm_iters
        if not warm_iters:
            output = self._runner.run(window)
            self._last = (window, output)
        else:  # only the frames that become final are upsampled; the others wait in the runner
            positions = range(self._next_emitted - window.start, final.stop)
            output = self._runner.run(window, positions=positions, warm_iters=warm_iters)
            window = Window(window.index, tuple(range(self._next_emitted, stop)))
            self._last = (window, None)
        self._runner.forget_before(index + 2 - schedule.window_size)  # the next window's first frame
        return self._take(window, output, stop)

    def close(self) -> list[tuple[int, Disparity]]:
        """End the stream: the frames not returned yet (the last window owns them); then ``[]``."""
        if self.closed:
            return []
        self.closed = True
        if self._runner is None:
            return []
        if self._last is None:
            # Fewer frames than the first window's end: the video's one window, from the caches.
            window = self.schedule.window(0, self.frames_pushed)
            self._last = (window, self._runner.run(window))
        window, output = self._last
        if output is None:  # warm pushes: the frames still waiting, from where the last push left them
            window = Window(window.index, tuple(range(self._next_emitted, self.frames_pushed)))
            output = self._runner.outputs(list(window.frames)) if window.frames else None
        frames = self._take(window, output, self.frames_pushed)
        self._runner.forget_before(None)
        self._runner, self._last = None, None
        return frames

    def _take(self, window: Window, output: Tensor | None, stop: int) -> list[tuple[int, Disparity]]:
        """The outputs of frames ``_next_emitted`` to ``stop - 1``, each in memory of its own."""
        frames = [(frame, owned(output[frame - window.start])) for frame in range(self._next_emitted, stop)]
        self._next_emitted = stop
        return frames

    def _checked(self, left: Frame, right: Frame, index: int) -> tuple[Tensor, Tensor]:
        """Both frames as float32 ``[3, H, W]``, of the first frame's size and dtype, or one error."""
        first = self._first
        frames = []
        for side, frame in (("left", left), ("right", right)):
            what = f"{side} frame {index}"
            checked = checked_frame(frame, what)
            dtype = str(getattr(frame, "dtype", "")).removeprefix("torch.")
            if first is None:
                first = (checked.shape, dtype)
            elif checked.shape != first[0]:
                raise ShapeError(
                    f"{what} is {tuple(checked.shape[-2:])} (H, W) but this stream's frames are "
                    f"{tuple(first[0][-2:])}; start another stream for another size"
                )
            elif dtype != first[1]:
                raise InputError(
                    f"{what} has dtype {dtype} but this stream's frames are {first[1]}; convert it (RGB in [0, 255])"
                )
            frames.append(checked)
        self._first = first
        return frames[0], frames[1]


def run_online(
    pairs: Iterable[tuple[Tensor, Tensor]],
    schedule: OnlineSchedule,
    network: BiDAStereoNet,
    flow: FlowBackend,
    device: torch.device,
    options: WindowOptions,
) -> Iterator[tuple[int, Tensor]]:
    """The push engine over an iterable of pairs: ``stream(..., schedule="online")``."""
    live = OnlineStream(schedule, network, flow, device, options)
    for left, right in pairs:
        yield from live.push(left, right)
    yield from live.close()

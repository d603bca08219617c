"""Temporal windowing: which frames each network call sees, and which outputs each frame keeps.

The network processes a *window* of consecutive frames jointly. A :class:`Schedule` decides the
windows of a video of ``T`` frames and, for each window, the positions whose outputs are final
(every frame's output comes from exactly one window, and frames are emitted in increasing
order). Build one with :func:`make_schedule`.

``"stream"`` (:class:`StreamSchedule`)
    Windows of ``window`` frames, consecutive ones sharing ``overlap`` frames: window ``k``
    covers ``[k * step, k * step + window)`` with ``step = window - overlap``. When the input
    ends before a window is full, that last window is moved back to ``[T - window, T)`` instead
    of being short, and it does not exist at all if the previous window already reaches ``T``.
    A video of ``T <= window`` frames is one window ``[0, T)``. Each frame's output comes from
    the window in which it is farthest from an edge (distance ``min(t - start, stop - 1 - t)``),
    ties going to the earlier window. The default overlap is ``max(1, window // 5)`` for
    ``window > 1`` (4 for ``window=20``), else 0.

``"official"`` (:class:`OfficialSchedule`)
    The authors' video procedure (``forward_batch_test``), ``window`` being their
    ``kernel_size``; see the class for the rules. It has no overlap setting and needs an even
    kernel of at least 2.

``"online"`` (:class:`OnlineSchedule`)
    Live use: a window ends at every frame (the newest), and frame ``t`` is final once frame
    ``t + lookahead`` has arrived; see the class for which window gives each frame its output.
    The push engine (:mod:`bidastereo.online`) emits a frame right after the window that owns it
    has run, not one window later as the loop below does.

Online contract
    Frames may come lazily from an unbounded iterable, so every decision is made online. The
    engine runs::

        k = 0; previous = None
        while True:
            read frames until schedule.frames_required(k) are known, or the input ends (total = T)
            current = schedule.window(k, total)          # total is None until the input ended
            if previous is not None:
                emit previous's outputs at schedule.emitted(previous, current, total)
            if current is None: break
            run the network on current.frames; previous = current; k += 1

    ``window(k, None)`` is only called once ``frames_required(k)`` frames have been read, and its
    answer depends on those frames only; ``emitted`` is called once the next window is decided,
    with the same ``total``. For every ``T`` the online run and a run that knows ``T`` from the
    start (:func:`plan`) give identical windows and emissions.

Latency
    A frame's output is final once the window after its own one is decided, that is after
    ``frames_required(k + 1)`` frames have been read (or the input ended), ``k`` being the
    frame's window; it is emitted before the network runs on window ``k + 1``. The most frames
    past a frame that must be read before its output is final (:attr:`Schedule.latency`) is

    * ``"stream"``: ``2 * window - overlap - 1`` (``window + step - 1``), reached by frame 0;
      a frame after the first window needs at most ``ceil((3 * step + window - 3) / 2)``
      (35 and 33 for ``window=20, overlap=4``);
    * ``"official"``: ``3 * kernel // 2 - 1``, reached by frame 0;
    * ``"online"``: ``min(lookahead, window - 1)`` with its push engine, which emits a frame as
      soon as its own window has run (this loop would add one frame).
"""

from __future__ import annotations

import abc
import operator
from dataclasses import dataclass
from typing import ClassVar, SupportsIndex

from ..errors import InputError


@dataclass(frozen=True)
class Window:
    """One network call: its number ``index`` and the source frame of each of its positions.

    ``frames`` is contiguous, except that the ``"official"`` schedule may repeat the video's
    last frame once at the end (the authors' appended frame, whose output is never emitted).
    """

    index: int
    frames: tuple[int, ...]

    @property
    def start(self) -> int:
        """The first source frame."""
        return self.frames[0]

    @property
    def stop(self) -> int:
        """One past the last source frame."""
        return self.frames[-1] + 1

    def __len__(self) -> int:
        """The number of positions (a repeated frame counts twice)."""
        return len(self.frames)


class Schedule(abc.ABC):
    """Decides the windows of a video and the positions whose outputs each window emits."""

    name: ClassVar[str]
    window_size: int

    @abc.abstractmethod
    def frames_required(self, index: int) -> int:
        """The frames to read (unless the input ends first) before window ``index`` is decided."""

    @abc.abstractmethod
    def window(self, index: int, total: int | None) -> Window | None:
        """Window ``index`` of a video of ``total`` frames (``None``: not ended yet), or ``None``.

        With ``total=None`` at least ``frames_required(index)`` frames must exist.
        """

    @abc.abstractmethod
    def emitted(self, window: Window, next_window: Window | None, total: int | None) -> range:
        """The positions of ``window`` whose outputs are final and come from it.

        ``next_window`` is ``window(window.index + 1, total)``; the frames emitted are
        ``window.frames[p]`` for ``p`` in the range, in increasing order.
        """

    @property
    @abc.abstractmethod
    def latency(self) -> int:
        """The most frames past a frame that must be read before that frame's output is final."""


def _integer(value: object, what: str) -> int:
    """``value`` as an ``int``, or an :class:`InputError` naming ``what``."""
    if isinstance(value, bool):
        raise InputError(f"{what} must be an integer, got {value!r}")
    try:
        return operator.index(value)  # type: ignore[arg-type]
    except TypeError:
        raise InputError(f"{what} must be an integer, got {value!r}") from None


@dataclass(frozen=True)
class StreamSchedule(Schedule):
    """Windows of ``window_size`` frames sharing ``overlap`` frames (see the module docstring).

    Why ``emitted`` needs only neighbouring windows: every window has the same length
    ``L = min(window_size, T)`` and the starts strictly increase (a moved-back last window
    exists only if ``T`` exceeds the previous stop, so it starts after the previous start).
    With equal lengths a frame's distance to the nearest edge is ``(L - 1) / 2 - |t - centre|``,
    so "farthest from an edge" means "nearest centre", and the nearest centre's window always
    contains ``t`` (``|t - c| <= |t - c'| <= (L - 1) / 2`` for any window ``c'`` containing it).
    Nearest-centre cells of increasing centres on a line are consecutive intervals bounded by the
    midpoints between neighbouring centres: window ``k`` wins exactly the frames ``t`` with
    ``midpoint(k - 1, k) < t <= midpoint(k, k + 1)`` (a tie goes to the earlier window). Each
    such interval holds at least one frame, since neighbouring midpoints are
    ``(start[k + 1] - start[k - 1]) / 2 >= 1`` apart, and lies inside window ``k``.
    """

    name: ClassVar[str] = "stream"
    window_size: int
    overlap: int

    def __post_init__(self) -> None:
        window_size = _integer(self.window_size, "window")
        if window_size < 1:
            raise InputError(f"window must be an integer >= 1, got {window_size}")
        overlap = _integer(self.overlap, "overlap")
        if not 0 <= overlap < window_size:
            raise InputError(
                f"overlap must be in [0, {window_size - 1}] (0 <= overlap < window) for "
                f"window {window_size}, got {overlap}"
            )
        object.__setattr__(self, "window_size", window_size)
        object.__setattr__(self, "overlap", overlap)

    @property
    def step(self) -> int:
        """The distance between the starts of consecutive regular windows."""
        return self.window_size - self.overlap

    @property
    def latency(self) -> int:
        """``2 * window - overlap - 1``: frame 0 waits for the second window to be decided."""
        return self.step + self.window_size - 1

    def frames_required(self, index: int) -> int:
        """Enough frames to know whether the regular window ``index`` is full."""
        return index * self.step + self.window_size

    def window(self, index: int, total: int | None) -> Window | None:
        """The regular window, the moved-back last one, or ``None`` past the end."""
        start = index * self.step
        if total is None or start + self.window_size <= total:
            return Window(index, tuple(range(start, start + self.window_size)))
        if index == 0:
            return Window(0, tuple(range(total))) if total > 0 else None
        previous_stop = start - self.step + self.window_size
        if previous_stop >= total:
            return None
        return Window(index, tuple(range(total - self.window_size, total)))

    def emitted(self, window: Window, next_window: Window | None, total: int | None) -> range:
        """The frames nearer this window's centre than its neighbours' (ties to the earlier)."""
        length = len(window)
        if window.index == 0:
            first = window.start
        else:
            # Only the last window can be moved back, so the previous one is a regular window.
            first = _first_won_by_later((window.index - 1) * self.step, window.start, length)
        if next_window is None:
            stop = window.stop
        else:
            stop = _first_won_by_later(window.start, next_window.start, length)
        return range(first - window.start, stop - window.start)


def _first_won_by_later(earlier_start: int, later_start: int, length: int) -> int:
    """The first frame nearer the later window's centre than the earlier's (equal lengths)."""
    # The centres' midpoint is (earlier_start + later_start + length - 1) / 2; a frame on it is
    # a tie and stays with the earlier window.
    return (earlier_start + later_start + length - 1) // 2 + 1


@dataclass(frozen=True)
class OfficialSchedule(Schedule):
    """The authors' windowing of ``forward_batch_test``, ``window_size`` being their kernel.

    If ``kernel >= T`` the video is one window. Otherwise ``stride = kernel // 2``; if
    ``(T - kernel) % stride == 1`` the last frame is appended once more (so no window has a
    single frame), giving ``T'`` frames. Windows start at ``0, stride, 2 * stride, ...`` below
    ``T'`` and take ``min(kernel, T' - start)`` frames. The first window keeps
    ``out[: -stride // 2]``; a later one keeps nothing if it has fewer than ``stride`` frames,
    ``out[stride // 2 :]`` if it is shorter than ``kernel``, else
    ``out[stride // 2 : -stride // 2]`` (``-stride // 2`` being ``(-stride) // 2``). The appended
    frame's output is dropped. Example, ``T=7, kernel=4``: windows ``(0, 1, 2, 3)`` keeps frames
    0-2, ``(2, 3, 4, 5)`` keeps 3-4, ``(4, 5, 6, 6)`` keeps 5-6, and ``(6, 6)`` keeps only the
    appended frame.

    Choice: windows emitting nothing (keeping nothing, or only the appended frame) are not
    returned, which saves their network calls and changes no output since the authors' windows
    are independent. Only the last window can be such a window.

    An odd kernel is rejected: the authors' keep rules then emit some frames twice.
    """

    name: ClassVar[str] = "official"
    window_size: int

    def __post_init__(self) -> None:
        kernel = _integer(self.window_size, "window")
        if kernel < 2 or kernel % 2:
            raise InputError(
                f"the 'official' schedule needs an even window (the authors' kernel_size) >= 2, "
                f"got {kernel}: with an odd kernel the authors' windowing emits some frames twice"
            )
        object.__setattr__(self, "window_size", kernel)

    @property
    def stride(self) -> int:
        """The distance between window starts, half the kernel."""
        return self.window_size // 2

    @property
    def latency(self) -> int:
        """``3 * kernel // 2 - 1``: frame 0 waits for the second window to be decided."""
        return self.stride + self.window_size - 1

    def frames_required(self, index: int) -> int:
        """Enough frames to know that window ``index`` is full."""
        return index * self.stride + self.window_size

    def window(self, index: int, total: int | None) -> Window | None:
        """The authors' window ``index``, or ``None`` past the last window that emits a frame."""
        start = index * self.stride
        if total is None:
            return Window(index, tuple(range(start, start + self.window_size)))
        if total <= self.window_size:
            return Window(0, tuple(range(total))) if index == 0 and total > 0 else None
        extended = total + 1 if (total - self.window_size) % self.stride == 1 else total
        if start >= extended:
            return None
        stop = min(start + self.window_size, extended)
        window = Window(index, tuple(min(frame, total - 1) for frame in range(start, stop)))
        return window if len(self.emitted(window, None, total)) > 0 else None

    def emitted(self, window: Window, next_window: Window | None, total: int | None) -> range:
        """The authors' kept positions of ``window``, less the appended frame.

        The answer does not depend on ``next_window``; ``total=None`` means more than a kernel
        of frames exist (the next window is decided), so the video is not a single window.
        """
        length = len(window)
        if total is not None and total <= self.window_size:
            return range(length)
        half_stride = self.stride // 2
        end_trim = (self.stride + 1) // 2  # out[: -stride // 2] drops ceil(stride / 2) outputs
        if window.index == 0:
            first, stop = 0, length - end_trim
        elif length < self.stride:
            return range(0)
        elif length < self.window_size:
            first, stop = half_stride, length
        else:
            first, stop = half_stride, length - end_trim
        if total is not None:
            # The position at (extended) frame index `total` is the appended frame.
            stop = min(stop, total - window.index * self.stride)
        return range(first, max(first, stop))


#: The ``"online"`` schedule's lookahead when a call gives none: 1, each frame's output from the
#: next push. Measured (docs/streaming.md), ``bidastereo-compact`` on the unseen family: against
#: the offline ``"stream"`` schedule, causal (0) costs 12% in EPE and 39% in TEPE, 1 costs 10% and
#: 4%, 2 costs 4% and gains 7%.
DEFAULT_LOOKAHEAD = 1
#: The ``"online"`` schedule's warm start when a call gives none (``0``: every push refines its
#: window through the whole cascade; docs/streaming.md measures both).
DEFAULT_WARM_ITERS = 0


@dataclass(frozen=True)
class OnlineSchedule(Schedule):
    """A window ending at every frame, for live use: frame ``t`` is final once ``t + lookahead`` arrived.

    Window ``k`` ends at frame ``n = k + first_end`` and covers ``[max(0, n - window + 1), n]``
    (shorter at the start of the video); ``first_end = min(lookahead, window - 1)``, since no frame
    takes its output from a window ending earlier. Frame ``t``'s output comes from the window in
    which it is farthest from an edge among those ending by ``t + lookahead``, ties going to the
    longer window, then to the earlier one: the window ending at

        ``end(t) = t + min(lookahead, max(centre, window - 1 - t))``, ``centre = (window - 1) // 2``,

    or at the last frame if the video ends first (the last window owns every frame left). So with
    ``lookahead=0`` a frame is the last of its window, where its next neighbour is missing and
    the network aligns it with itself (:func:`bidastereo.network.alignment.align_neighbours`,
    the authors' rule at any window's end); a larger lookahead moves it inwards, at most to the
    centre. ``end`` never decreases, so every window owns a run of consecutive frames, and it
    is ``t + lookahead`` for ``lookahead <= centre`` once ``t >= window - 1 - centre``.

    With ``lookahead >= window - 1`` the windows and owners are those of ``"stream"`` with
    ``overlap = window - 1`` (both take the most central window; tested).
    """

    name: ClassVar[str] = "online"
    window_size: int
    lookahead: int
    #: ``0``: every push refines its window through the whole cascade (the exact schedule above).
    #: ``k > 0``: a push continues the frames it shares with the previous one from where that push
    #: left them, with ``k`` iterations at the finest scale, and starts the new frame from its
    #: predecessor's state (a warm start; docs/streaming.md). The windows and owners are the same.
    warm_iters: int = DEFAULT_WARM_ITERS

    def __post_init__(self) -> None:
        window_size = _integer(self.window_size, "window")
        if window_size < 1:
            raise InputError(f"window must be an integer >= 1, got {window_size}")
        lookahead = _integer(self.lookahead, "lookahead")
        if lookahead < 0:
            raise InputError(
                f"lookahead must be an integer >= 0 (frames a frame waits for; 0: causal), got {lookahead}"
            )
        object.__setattr__(self, "window_size", window_size)
        object.__setattr__(self, "lookahead", lookahead)
        warm_iters = _integer(self.warm_iters, "warm_iters")
        if warm_iters < 0:
            raise InputError(
                f"warm_iters must be an integer >= 0 (finest-scale iterations per push; 0: the whole cascade "
                f"every push), got {warm_iters}"
            )
        object.__setattr__(self, "warm_iters", warm_iters)

    @property
    def centre(self) -> int:
        """The position of a full window's centre (the earlier of two)."""
        return (self.window_size - 1) // 2

    @property
    def first_end(self) -> int:
        """The frame that the first window ends at (on a video that long)."""
        return min(self.lookahead, self.window_size - 1)

    @property
    def latency(self) -> int:
        """``min(lookahead, window - 1)``: frame 0 waits for the first window."""
        return self.first_end

    def end(self, frame: int) -> int:
        """The last frame of the window that owns ``frame``'s output, on a video long enough."""
        return frame + min(self.lookahead, max(self.centre, self.window_size - 1 - frame))

    def frames_required(self, index: int) -> int:
        """The frames up to the window's end."""
        return index + self.first_end + 1

    def window(self, index: int, total: int | None) -> Window | None:
        """The window ending at ``index + first_end``; on a shorter video, window 0 ends at its last frame."""
        end = index + self.first_end
        if total is not None and end >= total:
            if index > 0 or total == 0:
                return None
            end = total - 1
        return Window(index, tuple(range(max(0, end - self.window_size + 1), end + 1)))

    def emitted(self, window: Window, next_window: Window | None, total: int | None) -> range:
        """The frames whose ``end`` is this window's last frame; the last window takes the rest."""
        last = window.frames[-1]
        first = window.start if window.index == 0 else self._first_owned_by(last)
        stop = window.stop if next_window is None else self._first_owned_by(last + 1)
        return range(first - window.start, stop - window.start)

    def _first_owned_by(self, last: int) -> int:
        """The first frame whose ``end`` is at least ``last`` (at most ``latency`` frames before it)."""
        return next(frame for frame in range(max(0, last - self.latency), last + 1) if self.end(frame) >= last)


_SCHEDULES: tuple[str, ...] = (StreamSchedule.name, OfficialSchedule.name, OnlineSchedule.name)


def make_schedule(
    name: str,
    window: SupportsIndex,
    overlap: SupportsIndex | None = None,
    lookahead: SupportsIndex | None = None,
    warm_iters: SupportsIndex | None = None,
) -> Schedule:
    """The schedule ``name`` (``"stream"``, ``"official"`` or ``"online"``) with windows of ``window`` frames.

    ``"stream"`` needs ``window >= 1`` and ``0 <= overlap < window``; ``overlap=None`` means
    ``max(1, window // 5)`` for ``window > 1``, else 0. ``"official"`` needs an even
    ``window >= 2`` (the authors' ``kernel_size``) and ``overlap=None``. ``"online"`` needs
    ``window >= 1``, ``overlap=None``, ``lookahead >= 0`` and ``warm_iters >= 0`` (``None``:
    :data:`DEFAULT_LOOKAHEAD`, :data:`DEFAULT_WARM_ITERS`; :attr:`OnlineSchedule.warm_iters`); ``lookahead`` and ``warm_iters`` belong to
    ``"online"`` only. Raises :class:`InputError` naming the bad value and what is allowed.
    """
    if name == OnlineSchedule.name:
        if overlap is not None:
            raise InputError(
                f"the 'online' schedule has no overlap setting (a window ends at every frame), got "
                f"overlap={overlap!r}; leave it None"
            )
        return OnlineSchedule(
            _integer(window, "window"), DEFAULT_LOOKAHEAD if lookahead is None else _integer(lookahead, "lookahead"),
            DEFAULT_WARM_ITERS if warm_iters is None else warm_iters,
        )
    for setting, value in (("lookahead", lookahead), ("warm_iters", warm_iters)):
        if value is not None and name in _SCHEDULES:
            raise InputError(f"{setting} applies to the 'online' schedule only, got {setting}={value!r} with {name!r}")
    if name == StreamSchedule.name:
        window_size = _integer(window, "window")
        if overlap is None:
            overlap = max(1, window_size // 5) if window_size > 1 else 0
        return StreamSchedule(window_size, _integer(overlap, "overlap"))
    if name == OfficialSchedule.name:
        if overlap is not None:
            raise InputError(
                f"the 'official' schedule has no overlap setting (its windows overlap by half "
                f"the kernel), got overlap={overlap!r}; leave it None"
            )
        return OfficialSchedule(_integer(window, "window"))
    valid = ", ".join(repr(valid_name) for valid_name in _SCHEDULES)
    raise InputError(f"unknown schedule {name!r}; valid names: {valid}")


def plan(schedule: Schedule, total: int) -> list[tuple[Window, range]]:
    """Every window of a ``total``-frame video with the positions it emits, in running order.

    This is the engine's loop with ``total`` known from the start, built on the online methods.
    """
    total = _integer(total, "total")
    if total < 0:
        raise InputError(f"total must be a frame count >= 0, got {total}")
    steps: list[tuple[Window, range]] = []
    current = schedule.window(0, total)
    while current is not None:
        following = schedule.window(current.index + 1, total)
        steps.append((current, schedule.emitted(current, following, total)))
        current = following
    return steps

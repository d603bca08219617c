"""Where a prediction run starts and stops: the parts of a video whose outputs equal the whole run's.

A :class:`Segment` is a part of a video that a run computes, with the frames whose files it
writes; :func:`plan_segments` cuts a video into segments for parallel runs
(:mod:`bidastereo.distributed`) and :func:`restart_segment` finds where a resumed run starts
(:mod:`bidastereo.jobs`). Both cut only where a run on the segment alone reproduces the windows
of the sequential run, checked by planning that run.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import InputError
from ..inference.schedule import Schedule, StreamSchedule, Window, plan

__all__ = ["STREAM_WARMUP_WINDOWS", "UNKNOWN_LENGTH", "Segment", "first_written_window_start", "plan_segments", "restart_segment"]

#: Windows a ``"stream"`` run that starts in the middle of a video runs before the first one
#: whose outputs it writes. The engine reuses the features and flows (and RAFT its frame
#: encodings) that the previous window computed, in batches whose composition depends on that
#: window, so a window's output is exactly the sequential run's only when the window before it
#: filled those caches as in that run too. Warm-up windows compute only those caches (encoder
#: and flow), not the refinement.
STREAM_WARMUP_WINDOWS = 2

#: The stop of a run over a video whose length is unknown (it runs to the end of the input).
UNKNOWN_LENGTH = 2**62


@dataclass(frozen=True)
class Segment:
    """A part of a video: the network runs on frames ``[start, stop)`` and the files of the frames
    in ``written`` are written; the others are the lead-in and the tail that give its windows
    (and the engine's caches) those of the sequential run. ``last``: the input ends at ``stop``."""

    start: int
    stop: int
    written: range
    last: bool


def _reproduced(
    schedule: Schedule,
    steps: list[tuple[Window, range]],
    run_window: int,
    first_window: int,
    stop_window: int,
    total: int,
    warmup: int,
) -> bool:
    """Whether a run from window ``run_window``'s start (to the end of window ``stop_window - 1``,
    or of the video) emits the frames of windows ``first_window .. stop_window - 1`` from the same
    windows as the whole run, each after at least ``warmup`` windows of its own (or from frame 0).
    An ``"online"`` run restarts at frame 0 only: restarted elsewhere, it would compute its first
    flow pair's frame encodings together, where the whole run computed them one push apart."""
    if run_window > 0 and schedule.name == "online":
        return False
    start = steps[run_window][0].start
    stop = total if stop_window == len(steps) else steps[stop_window - 1][0].stop
    part = plan(schedule, stop - start)
    for index in range(first_window, stop_window):
        position = index - run_window
        if position >= len(part) or (run_window > 0 and position < warmup):
            return False
        (window, emitted), (own_window, own_emitted) = steps[index], part[position]
        if own_window.frames != tuple(frame - start for frame in window.frames):
            return False
        own = {own_window.frames[slot] for slot in own_emitted}
        if any(window.frames[slot] - start not in own for slot in emitted):
            return False
    return True


def _warmup(schedule: Schedule) -> int:
    return STREAM_WARMUP_WINDOWS if isinstance(schedule, StreamSchedule) else 0


def plan_segments(schedule: Schedule, total: int, segment_frames: int) -> list[Segment]:
    """Cut a video of ``total`` frames into segments that write about ``segment_frames`` frames each.

    A segment starts on a window of the sequential run (:func:`~bidastereo.schedule.plan`) and
    writes the frames of whole windows. ``"stream"`` segments run :data:`STREAM_WARMUP_WINDOWS`
    windows before their first written one; ``"official"`` windows are independent and need
    none. A cut is made only where a run on the segment's frames alone reproduces every window
    it writes from (checked by planning that run), and a last segment shorter than half the
    others joins the one before it. With ``carry_state`` off, the segments' outputs are then
    those of the sequential run, bit for bit.
    """
    if segment_frames < 1:
        raise InputError(f"segment_frames must be at least 1, got {segment_frames}")
    steps = plan(schedule, total)
    warmup = _warmup(schedule)
    first = [window.frames[emitted.start] for window, emitted in steps] + [total]
    starts = [0]
    for index in range(1, len(steps)):
        if first[index] - first[starts[-1]] >= segment_frames and _reproduced(
            schedule, steps, max(0, starts[-1] - warmup), starts[-1], index, total, warmup
        ):
            starts.append(index)
    while len(starts) > 1 and (
        total - first[starts[-1]] < segment_frames / 2
        or not _reproduced(schedule, steps, max(0, starts[-1] - warmup), starts[-1], len(steps), total, warmup)
    ):
        starts.pop()
    segments = []
    for number, first_window in enumerate(starts):
        stop_window = starts[number + 1] if number + 1 < len(starts) else len(steps)
        last = stop_window == len(steps)
        segments.append(
            Segment(
                start=steps[max(0, first_window - warmup)][0].start,
                stop=total if last else steps[stop_window - 1][0].stop,
                written=range(first[first_window], first[stop_window]),
                last=last,
            )
        )
    return segments


def restart_segment(schedule: Schedule, total: int, written: range) -> tuple[Segment, int]:
    """Where a run that must write the frames ``written`` of a ``total``-frame video starts and stops.

    Returns the segment (its run, and ``written``) and the first window it writes from. The run
    starts :data:`STREAM_WARMUP_WINDOWS` windows (``"stream"``) before the window that emits
    ``written.start``, on the sequential run's grid, as :func:`plan_segments` cuts; where that
    run would not reproduce the sequential run's windows, earlier (frame 0 at the latest).
    """
    steps = plan(schedule, total)
    first = [window.frames[emitted.start] for window, emitted in steps]
    window_of = lambda frame: max(index for index, start in enumerate(first) if start <= frame)  # noqa: E731
    first_window, last_window = window_of(written.start), window_of(written.stop - 1)
    warmup = _warmup(schedule)
    for stop_window in dict.fromkeys((last_window + 1, len(steps))):
        for run_window in range(max(0, first_window - warmup), -1, -1):
            if _reproduced(schedule, steps, run_window, first_window, stop_window, total, warmup):
                last = stop_window == len(steps)
                stop = total if last else steps[stop_window - 1][0].stop
                return Segment(steps[run_window][0].start, stop, written, last), first_window
    raise AssertionError("the sequential run always reproduces itself")  # pragma: no cover


def first_written_window_start(schedule: Schedule, run: Segment) -> int:
    """Where, counted from ``run.start``, the run's window that emits its first written frame
    starts: the windows before it (the warm-up) need only fill the caches that later windows reuse."""
    if run.start == 0:
        return 0
    steps = plan(schedule, run.stop - run.start)
    first_written = run.written.start - run.start
    return next(window.start for window, emitted in steps if first_written in (window.frames[p] for p in emitted))

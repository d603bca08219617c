"""Tests of the temporal windowing schedules (pure Python, no network)."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bidastereo.errors import InputError
from bidastereo.inference.schedule import (
    DEFAULT_LOOKAHEAD,
    DEFAULT_WARM_ITERS,
    OfficialSchedule,
    OnlineSchedule,
    Schedule,
    StreamSchedule,
    Window,
    make_schedule,
    plan,
)
from bidastereo.inference.settings import resolve_settings

Step = tuple[Window, range]

totals = st.integers(min_value=1, max_value=150)


@st.composite
def stream_schedules(draw: st.DrawFn) -> Schedule:
    window = draw(st.integers(min_value=1, max_value=30))
    overlap = draw(st.none() | st.integers(min_value=0, max_value=window - 1))
    return make_schedule("stream", window, overlap)


official_schedules = st.integers(min_value=1, max_value=15).map(
    lambda half: make_schedule("official", 2 * half)
)
schedules = stream_schedules() | official_schedules


class _Reader:
    """Reveals a video's frames one at a time; its end is only known once a read fails."""

    def __init__(self, total: int) -> None:
        self._frames: Iterator[int] = iter(range(total))
        self.count = 0
        self.ended = False

    def read_until(self, count: int) -> None:
        while not self.ended and self.count < count:
            try:
                next(self._frames)
            except StopIteration:
                self.ended = True
            else:
                self.count += 1


def _spied(schedule: Schedule, reader: _Reader) -> Schedule:
    """A copy of ``schedule`` that checks every call (its own internal ones included) is allowed."""

    class Spied(type(schedule)):  # type: ignore[misc]
        def window(self, index: int, total: int | None) -> Window | None:
            if total is None:
                assert reader.count >= self.frames_required(index)
            else:
                assert reader.ended and total == reader.count
            return super().window(index, total)

        def emitted(self, window: Window, next_window: Window | None, total: int | None) -> range:
            if total is None:
                assert reader.count >= self.frames_required(window.index + 1)
            return super().emitted(window, next_window, total)

    fields = {field.name: getattr(schedule, field.name) for field in dataclasses.fields(schedule)}
    return Spied(**fields)


def _run_online(schedule: Schedule, total: int) -> tuple[list[Step], dict[int, int]]:
    """The engine's loop on a video of unknown length; also the frames read when each is emitted."""
    reader = _Reader(total)
    spied = _spied(schedule, reader)
    steps: list[Step] = []
    frames_read_at_emission: dict[int, int] = {}
    index = 0
    previous: Window | None = None
    while True:
        reader.read_until(spied.frames_required(index))
        known_total = reader.count if reader.ended else None
        current = spied.window(index, known_total)
        if previous is not None:
            positions = spied.emitted(previous, current, known_total)
            steps.append((previous, positions))
            for position in positions:
                frames_read_at_emission[previous.frames[position]] = reader.count
        if current is None:
            return steps, frames_read_at_emission
        previous = current
        index += 1


def _emitted_frames(steps: list[Step]) -> list[int]:
    return [window.frames[position] for window, positions in steps for position in positions]


def _distance_to_edge(window: Window, frame: int) -> int:
    return min(frame - window.start, window.stop - 1 - frame)


def _owners(steps: list[Step]) -> dict[int, Window]:
    return {
        window.frames[position]: window for window, positions in steps for position in positions
    }


# --- both schedules -----------------------------------------------------------------------------


@settings(max_examples=400, deadline=None)
@given(schedules, totals)
def test_online_equals_full_knowledge(schedule: Schedule, total: int) -> None:
    steps = plan(schedule, total)
    online_steps, frames_read_at_emission = _run_online(schedule, total)
    assert online_steps == steps
    for frame, frames_read in frames_read_at_emission.items():
        assert frames_read - 1 - frame <= schedule.latency
    if total >= schedule.frames_required(1):
        assert frames_read_at_emission[0] - 1 == schedule.latency  # the bound is reached


@settings(max_examples=400, deadline=None)
@given(schedules, totals)
def test_every_frame_emitted_once_in_order(schedule: Schedule, total: int) -> None:
    steps = plan(schedule, total)
    assert _emitted_frames(steps) == list(range(total))
    assert [window.index for window, _ in steps] == list(range(len(steps)))
    for window, positions in steps:
        assert len(positions) > 0  # no network call is wasted
        assert 0 <= positions.start and positions.stop <= len(window)
        assert window.stop <= total
        assert window.stop <= schedule.frames_required(window.index)  # uses only known frames
        distinct = sorted(set(window.frames))
        assert distinct == list(range(window.start, window.stop))
        assert list(window.frames[: len(distinct)]) == distinct  # contiguous, a repeat at the end


@pytest.mark.outside_annotations
def test_plan_of_an_empty_video_and_bad_totals() -> None:
    assert plan(make_schedule("stream", 5), 0) == []
    assert plan(make_schedule("official", 4), 0) == []
    with pytest.raises(InputError, match=r"total must be a frame count >= 0, got -1"):
        plan(make_schedule("stream", 5), -1)
    with pytest.raises(InputError, match=r"total must be an integer, got 2\.5"):
        plan(make_schedule("stream", 5), 2.5)  # type: ignore[arg-type]


def test_window_properties() -> None:
    window = Window(2, (4, 5, 6, 6))
    assert (window.start, window.stop, len(window)) == (4, 7, 4)


# --- stream -------------------------------------------------------------------------------------


@settings(max_examples=400, deadline=None)
@given(stream_schedules(), totals)
def test_stream_windows(schedule: StreamSchedule, total: int) -> None:
    steps = plan(schedule, total)
    windows = [window for window, _ in steps]
    length = min(schedule.window_size, total)
    if total <= schedule.window_size:
        assert windows == [Window(0, tuple(range(total)))]
    covered: set[int] = set()
    for window in windows:
        assert window.frames == tuple(range(window.start, window.start + length))
        regular_start = window.index * schedule.step
        assert window.start == regular_start or (
            window is windows[-1] and window.start == total - schedule.window_size
        )
        assert not set(window.frames) <= covered  # no window is already covered
        covered |= set(window.frames)


@settings(max_examples=400, deadline=None)
@given(stream_schedules(), totals)
def test_stream_frame_comes_from_its_most_central_window(
    schedule: StreamSchedule, total: int
) -> None:
    steps = plan(schedule, total)
    windows = [window for window, _ in steps]
    owners = _owners(steps)
    for frame in range(total):
        containing = [window for window in windows if window.start <= frame < window.stop]
        # max() keeps the first of equal keys: ties go to the earliest window. Comparing with
        # every window containing the frame checks that `emitted`, which looks only at the
        # neighbouring windows, finds the overall best one.
        best = max(containing, key=lambda window: _distance_to_edge(window, frame))
        assert owners[frame] == best


def test_stream_by_hand() -> None:
    # window 4, overlap 1 (step 3), T = 11: the fourth window is moved back to [7, 11).
    assert plan(make_schedule("stream", 4, 1), 11) == [
        (Window(0, (0, 1, 2, 3)), range(0, 4)),  # frame 3 ties with window 1: stays here
        (Window(1, (3, 4, 5, 6)), range(1, 4)),
        (Window(2, (6, 7, 8, 9)), range(1, 3)),  # frame 8 ties with window 3: stays here
        (Window(3, (7, 8, 9, 10)), range(2, 4)),
    ]
    # T = 10: the third window ends exactly at T, so there is no fourth one.
    assert [window.start for window, _ in plan(make_schedule("stream", 4, 1), 10)] == [0, 3, 6]


def test_stream_default_overlap() -> None:
    for window, overlap in [(1, 0), (2, 1), (5, 1), (9, 1), (10, 2), (20, 4)]:
        assert make_schedule("stream", window) == StreamSchedule(window, overlap)
    schedule = make_schedule("stream", 20)
    assert (schedule.name, schedule.window_size, schedule.latency) == ("stream", 20, 35)
    assert make_schedule("stream", np.int64(8), np.int64(2)) == StreamSchedule(8, 2)


# --- official -----------------------------------------------------------------------------------


def _authors_outputs(total: int, kernel: int) -> list[tuple[tuple[int, ...], int]]:
    """A literal transcription of the authors' windowing (``forward_batch_test``) on frame indices.

    Each network output is represented by ``(frames of its window, position in the window)``;
    returns the outputs kept, in the order of the final prediction.
    """
    video = list(range(total))
    length = len(video)
    if kernel >= length:
        return [(tuple(video), position) for position in range(length)]
    stride = kernel // 2
    extended = False
    if (length - kernel) % stride == 1:
        extended = True
        video = video + video[length - 1 : length]
        length = length + 1
    kept: list[list[tuple[tuple[int, ...], int]]] = []
    for start in range(0, length, stride):
        frames = tuple(video[start : min(start + kernel, length)])
        out = [(frames, position) for position in range(len(frames))]
        if len(kept) > 0 and len(out) >= stride:
            if len(out) < kernel:
                kept.append(out[stride // 2 :])
            else:
                kept.append(out[stride // 2 : -stride // 2])
        elif len(kept) == 0:
            kept.append(out[: -stride // 2])
    outputs = [output for part in kept for output in part]
    if extended:
        outputs = outputs[: length - 1]
    return outputs


@settings(max_examples=400, deadline=None)
@given(official_schedules, totals)
def test_official_matches_the_authors_loop(schedule: OfficialSchedule, total: int) -> None:
    steps = plan(schedule, total)
    ours = [(window.frames, position) for window, positions in steps for position in positions]
    assert ours == _authors_outputs(total, schedule.window_size)


def test_official_by_hand() -> None:
    schedule = make_schedule("official", 4)
    # T=7, kernel 4: stride 2, (7 - 4) % 2 == 1 so frame 6 is appended once more.
    assert plan(schedule, 7) == [
        (Window(0, (0, 1, 2, 3)), range(0, 3)),  # out[:-1]: frames 0, 1, 2
        (Window(1, (2, 3, 4, 5)), range(1, 3)),  # out[1:-1]: frames 3, 4
        (Window(2, (4, 5, 6, 6)), range(1, 3)),  # out[1:-1]: frames 5, 6 (not the copy)
    ]
    # The authors' fourth window (6, 6) keeps only the appended copy: it is not returned.
    assert schedule.window(3, 7) is None
    assert _authors_outputs(7, 4) == [
        ((0, 1, 2, 3), 0),
        ((0, 1, 2, 3), 1),
        ((0, 1, 2, 3), 2),
        ((2, 3, 4, 5), 1),
        ((2, 3, 4, 5), 2),
        ((4, 5, 6, 6), 1),
        ((4, 5, 6, 6), 2),
    ]
    assert plan(schedule, 4) == [(Window(0, (0, 1, 2, 3)), range(0, 4))]  # kernel >= T
    assert (schedule.name, schedule.window_size, schedule.latency) == ("official", 4, 5)


def test_odd_kernels_duplicate_frames_in_the_authors_loop() -> None:
    # Why odd kernels are rejected: the first window keeps frames 0-3, the next one 3-5.
    frames = [frames[position] for frames, position in _authors_outputs(8, 5)]
    assert frames[:6] == [0, 1, 2, 3, 3, 4]


# --- online -------------------------------------------------------------------------------------

online_schedules = st.builds(
    lambda window, lookahead: make_schedule("online", window, lookahead=lookahead),
    st.integers(min_value=1, max_value=30),
    st.integers(min_value=0, max_value=35),
)


@settings(max_examples=400, deadline=None)
@given(online_schedules, totals)
def test_online_windows_end_at_every_frame_and_each_frame_takes_the_most_central_one(
    schedule: OnlineSchedule, total: int
) -> None:
    steps = plan(schedule, total)
    assert _run_online(schedule, total)[0] == steps  # the methods keep the online contract
    assert _emitted_frames(steps) == list(range(total))
    for window, positions in steps:
        last = min(window.index + schedule.first_end, total - 1)
        assert window.frames == tuple(range(max(0, last - schedule.window_size + 1), last + 1))
        assert len(positions) > 0
    owners = _owners(steps)
    for frame in range(total):
        # Every window ending by frame + lookahead (or the last frame): the farthest from an edge,
        # ties to the longer window, then to the earlier one.
        ends = range(frame, min(frame + schedule.lookahead, total - 1) + 1)
        windows = [Window(0, tuple(range(max(0, end - schedule.window_size + 1), end + 1))) for end in ends]
        best = max(windows, key=lambda window: (_distance_to_edge(window, frame), len(window), -window.stop))
        assert owners[frame].frames == best.frames
        assert owners[frame].stop - 1 - frame <= schedule.latency


@settings(max_examples=200, deadline=None)
@given(st.integers(min_value=1, max_value=30), st.integers(min_value=0, max_value=5), totals)
def test_online_with_a_lookahead_of_the_window_is_the_stream_schedule_with_full_overlap(
    window: int, extra: int, total: int
) -> None:
    online = plan(make_schedule("online", window, lookahead=window - 1 + extra), total)
    assert online == plan(make_schedule("stream", window, window - 1), total)


def test_online_by_hand() -> None:
    # window 4, lookahead 1, T = 6: the window ending at frame 0 serves no frame and is not run.
    schedule = make_schedule("online", 4, lookahead=1)
    assert plan(schedule, 6) == [
        (Window(0, (0, 1)), range(0, 1)),
        (Window(1, (0, 1, 2)), range(1, 2)),
        (Window(2, (0, 1, 2, 3)), range(2, 3)),
        (Window(3, (1, 2, 3, 4)), range(2, 3)),  # frame 3, one before the end: lookahead 1
        (Window(4, (2, 3, 4, 5)), range(2, 4)),  # the last window takes frame 5 too
    ]
    assert (schedule.name, schedule.window_size, schedule.lookahead, schedule.latency) == ("online", 4, 1, 1)
    assert make_schedule("online", 20) == OnlineSchedule(20, DEFAULT_LOOKAHEAD, DEFAULT_WARM_ITERS)  # the settings' defaults
    assert resolve_settings({}, schedule="online")["lookahead"] == DEFAULT_LOOKAHEAD == 1
    assert make_schedule("online", 20, lookahead=50).latency == 19  # never past the first full window
    assert make_schedule("online", 20, lookahead=50).end(100) == 109  # later frames: at most to the centre


# --- invalid settings ---------------------------------------------------------------------------


@pytest.mark.outside_annotations
@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        (("stream", 0), r"window must be an integer >= 1, got 0"),
        (("stream", -3, 0), r"window must be an integer >= 1, got -3"),
        (("stream", 2.5), r"window must be an integer, got 2\.5"),
        (("stream", "20"), r"window must be an integer, got '20'"),
        (("stream", True), r"window must be an integer, got True"),
        (("stream", 5, 5), r"overlap must be in \[0, 4\] \(0 <= overlap < window\) for window 5, "
         r"got 5"),
        (("stream", 5, -1), r"overlap must be in \[0, 4\] .* got -1"),
        (("stream", 5, 1.0), r"overlap must be an integer, got 1\.0"),
        (("video", 5), r"unknown schedule 'video'; valid names: 'stream', 'official'"),
        (("official", 4, 2), r"'official' schedule has no overlap setting .* got overlap=2"),
        (("official", 5), r"even window .* >= 2, got 5: with an odd kernel the authors' "
         r"windowing emits some frames twice"),
        (("official", 0), r"even window .* >= 2, got 0"),
        (("official", 4.0), r"window must be an integer, got 4\.0"),
        (("online", 0), r"window must be an integer >= 1, got 0"),
        (("online", 5, 1), r"'online' schedule has no overlap setting .* got overlap=1"),
        (("online", 5, None, -1), r"lookahead must be an integer >= 0 \(frames a frame waits for; 0: causal\), got -1"),
        (("online", 5, None, 1.0), r"lookahead must be an integer, got 1\.0"),
        (("stream", 5, None, 2), r"lookahead applies to the 'online' schedule only, got lookahead=2 with 'stream'"),
        (("official", 4, None, 0), r"lookahead applies to the 'online' schedule only"),
    ],
)
def test_invalid_settings(arguments: tuple[object, ...], message: str) -> None:
    with pytest.raises(InputError, match=message):
        make_schedule(*arguments)  # type: ignore[arg-type]


def test_constructors_validate_too() -> None:
    with pytest.raises(InputError, match=r"overlap must be in \[0, 2\]"):
        StreamSchedule(3, 3)
    with pytest.raises(InputError, match=r"even window .* got 7"):
        OfficialSchedule(7)

"""Inference settings: their defaults, the rule that fills in those a call leaves out, and their check.

:mod:`bidastereo.model` (a call's settings) and :mod:`bidastereo.weights` (a checkpoint's
recommended settings) both read this module, so neither imports the other for it.
"""

from __future__ import annotations

import operator
from collections.abc import Mapping

from ..errors import InputError
from .schedule import DEFAULT_LOOKAHEAD, DEFAULT_WARM_ITERS, Schedule, make_schedule

#: The values of settings that neither the call nor the checkpoint gives. ``overlap``: None is
#: ``max(1, window // 5)``. ``carry_state`` is off: independent windows, which is what the released
#: and the compact checkpoints were trained for (docs/quality.md).
DEFAULT_SETTINGS: Mapping[str, object] = {
    "iters": 20, "window": 20, "overlap": None, "carry_state": False, "schedule": "stream",
}

# DEFAULT_LOOKAHEAD and DEFAULT_WARM_ITERS (the "online" schedule's lookahead and warm start when a
# call gives none) are the schedule's own defaults (bidastereo.inference.schedule), so that
# make_schedule and these settings have one value each; this module exports them too.
__all__ = [
    "DEFAULT_LOOKAHEAD", "DEFAULT_ONLINE_WINDOW", "DEFAULT_SETTINGS", "DEFAULT_WARM_ITERS", "check_settings",
    "resolve_settings",
]
#: The ``"online"`` schedule's window when a call gives none (a checkpoint's recommended window is
#: the offline schedules'): 5 frames measured as good as 10 online (EPE and TEPE within 2%) at 1.7x
#: the frames/s, since every push refines a whole window (docs/streaming.md).
DEFAULT_ONLINE_WINDOW = 5


def resolve_settings(
    recommended: Mapping[str, object],
    *,
    iters: int | None = None,
    window: int | None = None,
    overlap: int | None = None,
    carry_state: bool | None = None,
    schedule: str | None = None,
    lookahead: int | None = None,
    warm_iters: int | None = None,
) -> dict[str, object]:
    """The settings a call uses: each one given (not None), else recommended, else the default.

    A recommendation is used only where it is valid with the call's other settings, so that a
    caller's own ``window`` or ``schedule`` never meets an error about a value they did not give:
    the recommended ``overlap`` only with ``"stream"`` and when it is smaller than the window;
    ``carry_state=True`` only with ``"stream"``; the recommended ``window`` with ``"official"``
    only when it is even (the authors' ``kernel_size``); ``"online"`` takes :data:`DEFAULT_ONLINE_WINDOW`
    (a recommended window is the offline schedules'). ``lookahead`` is in the result only
    when given or with ``"online"`` (default :data:`DEFAULT_LOOKAHEAD`; checkpoints recommend
    none); so is ``warm_iters`` (default :data:`DEFAULT_WARM_ITERS`). Values are not validated here.
    """

    def chosen(name: str, given: object) -> object:
        if given is not None:
            return given
        value = recommended.get(name)
        return DEFAULT_SETTINGS[name] if value is None else value

    def is_integer(value: object) -> bool:
        return isinstance(value, int) and not isinstance(value, bool)

    schedule = chosen("schedule", schedule)
    if window is None and schedule == "online":
        window = DEFAULT_ONLINE_WINDOW
    elif window is None:
        window = chosen("window", None)
        if schedule == "official" and is_integer(window) and (window < 2 or window % 2):
            window = DEFAULT_SETTINGS["window"]
    stream = schedule == "stream"
    if overlap is None and stream:
        suggested = recommended.get("overlap")
        if is_integer(suggested) and is_integer(window) and suggested < window:
            overlap = suggested
    if carry_state is None and stream:
        carry_state = recommended.get("carry_state")
    settings = {
        "iters": chosen("iters", iters), "window": window, "overlap": overlap,
        "carry_state": False if carry_state is None else carry_state,
        "schedule": schedule,
    }
    if lookahead is not None or schedule == "online":
        settings["lookahead"] = DEFAULT_LOOKAHEAD if lookahead is None else lookahead
    if warm_iters is not None or schedule == "online":
        settings["warm_iters"] = DEFAULT_WARM_ITERS if warm_iters is None else warm_iters
    return settings


def check_settings(
    *, iters: object, window: object, overlap: object, carry_state: object, schedule: object,
    lookahead: object = None, warm_iters: object = None,
) -> tuple[int, Schedule, bool]:
    """Check inference settings together; return ``(iters, schedule, carry_state)``.

    One :class:`InputError` for the first bad value: ``iters`` an even integer >= 2,
    ``carry_state`` True, False or None (off), ``schedule``/``window``/``overlap``/``lookahead``/``warm_iters``
    as :func:`~bidastereo.schedule.make_schedule` takes them, and ``carry_state=True`` only with
    ``"stream"`` or ``"online"`` without ``warm_iters``. Calls and checkpoints' recommendations are checked by this one function.
    """
    given = iters
    try:
        iters = operator.index(iters) if not isinstance(iters, bool) else None
    except TypeError:
        iters = None
    if iters is None or iters < 2 or iters % 2:
        raise InputError(f"iters must be an even integer >= 2, got {given!r} (half of them run at 1/16 and 1/8)")
    if carry_state is not None and not isinstance(carry_state, bool):
        raise InputError(f"carry_state must be True, False or None, got {carry_state!r}")
    plan = make_schedule(schedule, window, overlap, lookahead, warm_iters)
    if carry_state and plan.name == "official":
        raise InputError(
            "carry_state=True needs schedule='stream' or 'online': the official schedule's windows are independent"
        )
    if carry_state and getattr(plan, "warm_iters", 0):
        raise InputError(
            "carry_state=True has no effect with warm_iters: a warm push carries every frame's whole state; "
            "set warm_iters=0 to carry the motion state into windows refined from the start"
        )
    return iters, plan, bool(carry_state)

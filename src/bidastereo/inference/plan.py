"""A run's inference plan: every setting resolved and checked once (:class:`InferencePlan`, frozen).

:meth:`InferencePlan.resolve` applies the rule of :func:`~bidastereo.inference.settings.resolve_settings`
(given, else the checkpoint's recommendation, else the default) and the checks of
:func:`~bidastereo.inference.settings.check_settings`. The model's ``predict``, ``stream`` and
``online`` take a plan as it is (``plan=``), and :meth:`InferencePlan.record` is what a run
records of it (``predict.json`` of a job or a live run), so that a job resolves its settings in
one place and runs exactly what it wrote down.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from ..errors import InputError
from .schedule import Schedule
from .settings import check_settings, resolve_settings

__all__ = ["InferencePlan"]


@dataclass(frozen=True)
class InferencePlan:
    """How a run uses the network: checked values only (build one with :meth:`resolve`).

    ``precision`` is the one asked for (``"auto"`` included); the model resolves it for its device.
    ``flow``: a registered backend's name, or ``None`` for the model's own backend. ``engine``: the
    engine the model must have been loaded with (``from_pretrained(engine=...)``, which checks the name).
    """

    iters: int
    schedule: Schedule
    carry_state: bool
    precision: str = "fp32"
    flow: str | None = None
    engine: str = "pytorch"

    @classmethod
    def resolve(
        cls,
        recommended: Mapping[str, object],
        *,
        iters: int | None = None,
        window: int | None = None,
        overlap: int | None = None,
        carry_state: bool | None = None,
        schedule: str | None = None,
        lookahead: int | None = None,
        warm_iters: int | None = None,
        precision: str = "fp32",
        flow: str | None = None,
        engine: str = "pytorch",
    ) -> InferencePlan:
        """Each setting given (not ``None``), else ``recommended``'s where valid, else the default;
        all checked together: one :class:`~bidastereo.errors.InputError` for the first bad one."""
        chosen = resolve_settings(
            recommended, iters=iters, window=window, overlap=overlap, carry_state=carry_state, schedule=schedule,
            lookahead=lookahead, warm_iters=warm_iters,
        )  # fmt: skip
        iters, plan, carry_state = check_settings(**chosen)
        if engine != "pytorch" and getattr(plan, "warm_iters", 0):
            raise InputError(f"engine={engine!r} runs whole windows; warm_iters needs engine='pytorch'")
        return cls(iters, plan, carry_state, precision, flow, engine)

    def record(self) -> dict[str, object]:
        """The settings as a run reports them (``result.settings``, ``predict.json``): iters,
        window, overlap, carry_state, schedule, flow (when named), precision; lookahead and
        warm_iters with the ``"online"`` schedule."""
        schedule = self.schedule
        return {
            "iters": self.iters,
            "window": schedule.window_size,
            "overlap": getattr(schedule, "overlap", None),
            "carry_state": self.carry_state,
            "schedule": schedule.name,
        } | ({"flow": self.flow} if self.flow is not None else {}) | {"precision": self.precision} | (
            {"lookahead": schedule.lookahead, "warm_iters": schedule.warm_iters} if schedule.name == "online" else {}
        )

"""The motion states a carrying run's windows start from, stored so that a resume is exact.

With ``carry_state=True`` a frame depends on every window before it; a run stores the state each
window starts from (1/16 resolution: a few kilobytes) in ``OUT/motion_states/``, and a resume
replaces the state of the first window it writes with the stored one (:mod:`bidastereo.jobs`).
"""

from __future__ import annotations

import logging
import re
from collections.abc import Mapping
from pathlib import Path

from torch import Tensor

from ..io import remove_stale_temporaries
from ..atomic import write_bytes_atomically
from .segments import STREAM_WARMUP_WINDOWS

__all__ = ["KEPT_MOTION_STATES", "MOTION_STATE_FOLDER", "MotionStateStore"]

logger = logging.getLogger(__name__)

#: The folder of ``OUT`` where a ``carry_state=True`` run stores the motion states its windows start from.
MOTION_STATE_FOLDER = "motion_states"

#: How many windows' motion states a run keeps (the latest); a resume needs the one of the
#: window that emits the first missing frame, which is among the last few a killed run reached.
KEPT_MOTION_STATES = STREAM_WARMUP_WINDOWS + 2


class MotionStateStore:
    """The motion states windows start from, one ``.safetensors`` file per window, the latest kept."""

    def __init__(self, folder: Path, enabled: bool) -> None:
        self.folder, self.enabled = folder, enabled

    def path(self, window_start: int) -> Path:
        return self.folder / f"window_{window_start:06d}.safetensors"

    def clear(self) -> None:
        if self.folder.is_dir():
            for path in self.folder.glob("window_*.safetensors"):
                path.unlink()

    def save(self, window_start: int, states: Mapping[int, Tensor]) -> None:
        from safetensors.torch import save

        self.folder.mkdir(parents=True, exist_ok=True)
        for path in remove_stale_temporaries(self.folder):
            logger.info("removed %s, left by an interrupted run", path)
        tensors = {f"frame_{frame}": state.detach().to("cpu").contiguous().clone() for frame, state in states.items()}
        write_bytes_atomically(self.path(window_start), save(tensors), overwrite=True)
        for old in sorted(self.folder.glob("window_*.safetensors"))[:-KEPT_MOTION_STATES]:
            old.unlink(missing_ok=True)

    def load(self, window_start: int) -> dict[int, Tensor] | None:
        from safetensors.torch import load_file

        path = self.path(window_start)
        if not path.is_file():
            return None
        return {int(re.sub(r"^frame_", "", key)): value for key, value in load_file(str(path)).items()}

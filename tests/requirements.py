"""What a test does when something it needs is not on this machine: skip, or fail under CI."""

from __future__ import annotations

import os
from typing import NoReturn

import pytest


def skip_unless_required(message: str, variable: str) -> NoReturn:
    """Skip with ``message``, or fail with it when ``variable`` is ``1`` (``.ci/run`` sets the
    ``BIDASTEREO_REQUIRE_*`` variables, so that what CI must run cannot be skipped there)."""
    if os.environ.get(variable) == "1":
        pytest.fail(f"{message}; {variable}=1 makes this an error", pytrace=False)
    pytest.skip(message)

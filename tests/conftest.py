"""Shared fixtures: the authors' reference outputs and a model loaded with their weights.

Golden tests need ``../shared/reference`` (or ``$BIDASTEREO_REFERENCE_DIR``). Where it is
missing they are skipped with the reason, except when ``BIDASTEREO_REQUIRE_REFERENCE=1``
(set by ``.ci/run``): then they fail, so CI can never pass without checking the numerics.

``BIDASTEREO_TYPECHECK=1`` (set by ``.ci/run``) checks every annotated function of the package
at run time (jaxtyping shapes and dtypes, with beartype): ``bidastereo/__init__.py`` installs the
hook when the variable is set, and conftest imports the package before any test module does.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

TYPECHECK = os.environ.get("BIDASTEREO_TYPECHECK") == "1"
if TYPECHECK and any(name == "bidastereo" or name.startswith("bidastereo.") for name in sys.modules):
    raise pytest.UsageError("BIDASTEREO_TYPECHECK=1, but bidastereo was imported before tests/conftest.py")
import bidastereo  # noqa: E402,F401  (the package installs the checker itself when the variable is set)
import numpy as np  # noqa: E402
import torch  # noqa: E402
from requirements import skip_unless_required  # noqa: E402
from safetensors.torch import load_file  # noqa: E402

DEFAULT_REFERENCE_DIR = Path(__file__).resolve().parents[2] / "shared" / "reference"

# Inference asked for bf16 runs fp32 on a CPU without bf16 arithmetic (bidastereo.precision.
# resolve_precision); the tests of bf16 mean bf16's function, so they ask for it explicitly there
# (its float32-kernel route), and the tests of that fallback unset the variable.
from bidastereo.precision import CPU_BF16_ENV, cpu_has_bf16_arithmetic  # noqa: E402

if not cpu_has_bf16_arithmetic():
    os.environ.setdefault(CPU_BF16_ENV, "float32")


@pytest.fixture(autouse=True)
def _seeded_global_generators():
    """Seed torch's and NumPy's global generators before each test: a test that draws from them
    sees the same numbers in every run and in any order, so it passes or fails for good (an
    example's unseeded draw, which failed for 1 seed in 5, once failed CI). Hypothesis draws its
    own examples."""
    torch.manual_seed(0)
    np.random.seed(0)
    yield


@pytest.fixture(autouse=True)
def _checker_off_outside_annotations(request: pytest.FixtureRequest):
    """Turn the checker off in tests marked ``outside_annotations``: they pass values the
    annotations exclude on purpose (to pin the error users get without the checker) or
    stand-ins for annotated types."""
    if not (TYPECHECK and request.node.get_closest_marker("outside_annotations")):
        yield
        return
    import jaxtyping

    jaxtyping.config.update("jaxtyping_disable", True)
    try:
        yield
    finally:
        jaxtyping.config.update("jaxtyping_disable", False)


def reference_path() -> Path:
    return Path(os.environ.get("BIDASTEREO_REFERENCE_DIR", DEFAULT_REFERENCE_DIR))


@pytest.fixture(scope="session")
def reference_dir() -> Path:
    path = reference_path()
    if not (path / "weights.safetensors").is_file():
        skip_unless_required(f"reference fixtures not found at {path} (set BIDASTEREO_REFERENCE_DIR)", "BIDASTEREO_REQUIRE_REFERENCE")
    return path


@pytest.fixture(scope="session")
def golden_forward(reference_dir: Path) -> dict[str, torch.Tensor]:
    return load_file(str(reference_dir / "golden_forward.safetensors"))


@pytest.fixture(scope="session")
def golden_video(reference_dir: Path) -> dict[str, torch.Tensor]:
    return load_file(str(reference_dir / "golden_video.safetensors"))


@pytest.fixture(scope="session")
def reference_weights(reference_dir: Path) -> Path:
    return reference_dir / "weights.safetensors"


@pytest.fixture(scope="session")
def reference_model(reference_weights: Path):
    from bidastereo import StereoVideoModel

    return StereoVideoModel.from_pretrained(reference_weights, device="cpu")


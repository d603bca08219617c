"""Shared fixtures: the authors' reference outputs and a model loaded with their weights.

Golden tests need ``../shared/reference`` (or ``$BIDASTEREO_REFERENCE_DIR``). Where it is
missing they are skipped with the reason, except when ``BIDASTEREO_REQUIRE_REFERENCE=1``
(set by ``.ci/run``): then they fail, so CI can never pass without checking the numerics.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

DEFAULT_REFERENCE_DIR = Path(__file__).resolve().parents[2] / "shared" / "reference"


def reference_path() -> Path:
    return Path(os.environ.get("BIDASTEREO_REFERENCE_DIR", DEFAULT_REFERENCE_DIR))


@pytest.fixture(scope="session")
def reference_dir() -> Path:
    path = reference_path()
    if not (path / "weights.safetensors").is_file():
        message = f"reference fixtures not found at {path} (set BIDASTEREO_REFERENCE_DIR)"
        if os.environ.get("BIDASTEREO_REQUIRE_REFERENCE") == "1":
            pytest.fail(message + "; BIDASTEREO_REQUIRE_REFERENCE=1 makes this an error", pytrace=False)
        pytest.skip(message)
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


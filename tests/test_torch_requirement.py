"""pyproject.toml's torch requirement: no lower than the PyTorch features the package uses need,
and admitting the version the tests run on."""

from __future__ import annotations

import re
from pathlib import Path

import torch
from packaging.requirements import Requirement
from packaging.version import Version

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"


def torch_requirement() -> Requirement:
    (line,) = re.findall(r'^\s*"(torch[<>=!~ ].*?)",', PYPROJECT.read_text(), flags=re.MULTILINE)
    return Requirement(line)


def test_the_floor_has_every_feature_the_package_uses():
    """autocast on MPS (precision="fp16" there) 2.5, torch.get_autocast_dtype 2.4,
    torch.amp.GradScaler 2.3, Conv3d on MPS (which default_device() may pick) 2.2."""
    requirement = torch_requirement()
    floors = [Version(spec.version) for spec in requirement.specifier if spec.operator == ">="]
    assert floors and min(floors) >= Version("2.5"), requirement
    assert not requirement.specifier.contains("2.4.1")


def test_the_range_admits_the_tested_versions():
    requirement = torch_requirement()
    assert requirement.specifier.contains("2.13.0")
    assert requirement.specifier.contains(Version(torch.__version__).base_version)

"""``benchmarks/gpu_smoke.py`` runs end to end on the CPU (``--tiny``), its CUDA parts skipped with
their reason, so that the check to run on the first GPU cannot rot."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_smoke.py"


@pytest.mark.slow
def test_the_gpu_smoke_check_runs_on_the_cpu_with_the_cuda_parts_skipped(tmp_path: Path):
    environment = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}  # a local Ray instance on loopback only
    result = subprocess.run(
        [sys.executable, str(SCRIPT), "--tiny", "--device", "cpu", "--json", str(tmp_path / "smoke.json")],
        cwd=tmp_path, env=environment, capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    results = json.loads((tmp_path / "smoke.json").read_text())["results"]
    assert list(results) == ["device", "exactness", "precisions", "memory", "training", "ray"]
    assert results["device"]["bf16"] == "yes"
    assert results["exactness"] == {"skipped": "compares the CPU against CUDA, and the device is cpu"}
    assert "max |difference|" in results["precisions"]["bf16"]
    assert results["precisions"]["fp16"].startswith("skipped: no: precision 'fp16' needs a CUDA or MPS device")
    assert all("seconds_per_frame" in row for row in results["memory"].values()) and len(results["memory"]) == 2
    assert results["training"]["bf16"]["resumed at step"] == 1 and results["training"]["bf16"]["final step"] == 2
    assert results["training"]["fp16"].startswith("skipped: training in precision 'fp16' needs a CUDA device")
    if importlib.util.find_spec("ray") is None:
        assert results["ray"] == {"skipped": 'Ray is not installed (pip install ".[ray]")'}
    else:
        assert results["ray"]["gpus_per_task=0.0"] == {"status": "done", "error": None, "devices": ["cpu"]}
        assert results["ray"]["gpus_per_task=1.0"] == "skipped: the cluster has no GPU"

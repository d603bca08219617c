"""Every script of ``examples/`` runs, as a user runs it (``python examples/NAME.py``), on its own
tiny input (a synthetic clip, the packaged compact model), so that no example can rot."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # runs every example in its own interpreter

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_every_example_is_tested():
    assert sorted(path.name for path in EXAMPLES.glob("*.py")) == sorted([*EXPECTED, *TESTED_ELSEWHERE])


#: Examples that need what another module builds, and are run there: onnx_window.py needs an
#: exported graph (minutes to export), which tests/test_export.py has.
TESTED_ELSEWHERE = {"onnx_window.py": "tests/test_export.py"}


EXPECTED = {
    "embed_predict.py": "mean error",
    "long_video_in_chunks.py": "frame   11:",
    "precomputed_flow_backend.py": "a missing pair is reported",
    "testing_your_primitives.py": "test_warp_by_a_constant_flow_moves_the_image: ok",
    "many_videos.py": "out2",
    "live_camera.py": "(at the end)",
    "own_rig.py": "on the left image's pixels",
    "adapt_to_footage.py": "the original is unchanged",
}


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_the_example_runs(name: str, tmp_path: Path):
    arguments = [str(tmp_path / "out")] if name in ("embed_predict.py", "many_videos.py", "own_rig.py", "adapt_to_footage.py") else []
    environment = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    if name == "many_videos.py":
        environment["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"  # a local instance must use loopback only
    result = subprocess.run(
        [sys.executable, str(EXAMPLES / name), *arguments],
        cwd=tmp_path, env=environment, capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    assert EXPECTED[name] in result.stdout, result.stdout

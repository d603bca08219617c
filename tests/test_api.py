"""The public surface: what `import bidastereo` offers, and the README's example, end to end."""

from __future__ import annotations

import re
import threading
from functools import partial
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import bidastereo

README = Path(__file__).resolve().parents[1] / "README.md"


def test_public_api_surface():
    assert sorted(bidastereo.__all__) == sorted([
        "PRETRAINED", "BiDAStereoConfig", "BiDAStereoError", "CheckpointError", "DISFlow", "DisparityResult",
        "DownloadError", "EncoderConfig", "FlowBackend", "FlowBackendError", "InputError", "OutputExistsError",
        "RAFTConfig", "RAFTFlow", "ReadError", "ShapeError", "StereoConfig", "StereoVideoModel", "list_pretrained",
        "register_flow_backend", "registered_flow_backends",
    ])
    for name in bidastereo.__all__:
        assert getattr(bidastereo, name) is not None
    assert bidastereo.list_pretrained() == ["bidastereo-compact", "bidastereo-fast", "bidastereo-sf", "bidastereo-sf-dr"]


def test_errors_are_also_builtin_exceptions():
    assert issubclass(bidastereo.InputError, ValueError)
    assert issubclass(bidastereo.ShapeError, bidastereo.InputError)
    assert issubclass(bidastereo.ReadError, OSError)
    assert issubclass(bidastereo.OutputExistsError, FileExistsError)
    assert all(issubclass(getattr(bidastereo, n), bidastereo.BiDAStereoError) for n in bidastereo.__all__ if n.endswith("Error") and n != "BiDAStereoError")


def readme_example() -> str:
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    return next(block for block in blocks if "from_pretrained" in block)


class QuietHandler(SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


@pytest.mark.golden
@pytest.mark.slow
def test_the_readme_example_runs(reference_weights, tmp_path, monkeypatch):
    """Download by name from a local mirror, read a frame folder, predict and stream."""
    from safetensors.torch import load_file

    mirror = tmp_path / "mirror"
    mirror.mkdir()
    torch.save({"model": load_file(str(reference_weights))}, mirror / "bidastereo_sf_dr.pth")
    server = ThreadingHTTPServer(("127.0.0.1", 0), partial(QuietHandler, directory=str(mirror)))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        monkeypatch.setenv("BIDASTEREO_WEIGHTS_URL", f"http://127.0.0.1:{server.server_port}")
        monkeypatch.setenv("BIDASTEREO_CACHE", str(tmp_path / "cache"))
        monkeypatch.chdir(tmp_path)
        rng = np.random.default_rng(0)
        for side in ("left", "right"):
            folder = tmp_path / "scene" / side
            folder.mkdir(parents=True)
            for index in range(2):
                cv2.imwrite(str(folder / f"{index:04d}.png"), rng.integers(0, 256, (24, 32, 3), dtype=np.uint8))
        code = readme_example().replace("...", "pass")
        namespace: dict = {}
        exec(compile(code, str(README), "exec"), namespace)
    finally:
        server.shutdown()
        server.server_close()
    result = namespace["result"]
    assert result.disparity.shape == (2, 24, 32) and torch.isfinite(result.disparity).all()
    assert torch.equal(namespace["disparity"], result.disparity[-1])
    assert (tmp_path / "cache" / "bidastereo_sf_dr.pth").is_file()


def test_public_tensor_functions_carry_shape_annotations():
    """jaxtyping annotations on the surface (the boundary checks them with clear errors)."""
    import typing

    from bidastereo import ops
    from bidastereo.flow import FlowBackend
    from bidastereo.network import BiDAStereoNet

    functions = [
        bidastereo.StereoVideoModel.predict, bidastereo.StereoVideoModel.stream, FlowBackend.compute,
        BiDAStereoNet.encode, BiDAStereoNet.refine, ops.warp, ops.bilinear_sample, ops.local_correlation,
        ops.convex_upsample, ops.resize_flow, ops.coordinate_grid, ops.Padding.pad, ops.Padding.crop,
    ]
    for function in functions:
        hints = typing.get_type_hints(function)
        assert any("jaxtyping" in repr(hint) or "height" in repr(hint) for hint in hints.values()), function.__qualname__
    assert "height width" in repr(typing.get_type_hints(bidastereo.DisparityResult)["disparity"])

"""The shipped ``bidastereo-compact`` checkpoint: it loads offline and keeps its quality.

A regression test, not a benchmark: two fixed held-out synthetic clips (test seeds, never used in
training), the model's recommended settings, and a bound on the EPE set from the value measured
when the checkpoint was made (docs/quality.md has the full measurement, benchmarks/quality.py
makes it). A change to the network, the flow backend, the schedule or the weights that makes the
model worse fails here.
"""

from __future__ import annotations

import urllib.request

import pytest

from bidastereo import BiDAStereoConfig, StereoVideoModel, list_pretrained
from bidastereo.metrics import sequence_metrics
from bidastereo.synthetic import SceneOptions, generate_clip
from bidastereo.training import TEST_SEED

#: EPE (px) of each regression clip with the shipped file (compact-general-stream, step 250),
#: measured on an Intel Xeon Skylake on 2026-12-15 (the run is deterministic on a CPU), and the
#: bound tested, 7% above. compact-general step 500 measured 6.982 and 2.611 on them, 0.2.0's
#: file 6.345 and 2.965.
MEASURED_EPE = {TEST_SEED + 1000: 7.473, TEST_SEED + 1001: 2.584}
EPE_BOUND = {seed: round(1.07 * epe, 2) for seed, epe in MEASURED_EPE.items()}


@pytest.fixture(scope="module")
def compact() -> StereoVideoModel:
    return StereoVideoModel.from_pretrained("bidastereo-compact", device="cpu")


def test_the_compact_model_is_packaged_and_loads_without_network(monkeypatch):
    def no_network(*args, **kwargs):
        raise AssertionError("bidastereo-compact must not touch the network")

    monkeypatch.setattr(urllib.request, "urlopen", no_network)
    monkeypatch.setenv("BIDASTEREO_CACHE", "/nonexistent/cache")
    model = StereoVideoModel.from_pretrained("bidastereo-compact", device="cpu")
    assert "bidastereo-compact" in list_pretrained()
    assert model.config == BiDAStereoConfig.compact()
    assert model.raft is None and model.flow.name == "dis"
    assert model.recommended["iters"] > 0 and "window" in model.recommended
    assert model.metadata["recipe"]["config"] == "compact"
    assert model.metadata["steps_done"] == model.metadata["recipe"]["steps"]


def test_the_compact_model_keeps_its_accuracy_on_held_out_clips(compact):
    options = SceneOptions(height=128, width=160, frames=8)
    for seed, bound in EPE_BOUND.items():
        clip = generate_clip(seed, options)
        disparity = compact.predict(clip.left, clip.right).disparity
        epe = sequence_metrics(disparity, clip.disparity, strict=True)["epe_mean"]
        assert epe < bound, f"EPE {epe:.3f} px on regression clip {seed}, measured {MEASURED_EPE[seed]}"


def test_bf16_keeps_the_compact_models_accuracy_within_two_percent(compact):
    """The issue's bound for reduced precision; on this clip the shipped file's bf16 measured -0.19%
    EPE (docs/quality.md has bf16 on the benchmark's sets)."""
    clip = generate_clip(TEST_SEED + 1000, SceneOptions(height=128, width=160, frames=8))
    errors = {
        precision: sequence_metrics(compact.predict(clip.left, clip.right, precision=precision).disparity,
                                    clip.disparity, strict=True)["epe_mean"]
        for precision in ("fp32", "bf16")
    }
    assert abs(errors["bf16"] - errors["fp32"]) <= 0.02 * errors["fp32"], errors

"""The packaged checkpoints, ``bidastereo-compact`` and ``bidastereo-fast``: they load offline and
keep their quality.

A regression test, not a benchmark: two fixed held-out synthetic clips (test seeds, never used in
training), each model's recommended settings, and a bound on the EPE set from the value measured
when the checkpoint was made (docs/quality.md has the full measurement, benchmarks/quality.py
makes it). A change to the network, the flow backend, the schedule or the weights that makes a
model worse fails here.
"""

from __future__ import annotations

import urllib.request
from dataclasses import dataclass

import pytest

from bidastereo import BiDAStereoConfig, StereoVideoModel, list_pretrained
from bidastereo.metrics import sequence_metrics
from bidastereo.training.synthetic import SceneOptions, generate_clip
from bidastereo.training import TEST_SEED

pytestmark = pytest.mark.slow  # predicts clips with the packaged models


@dataclass(frozen=True)
class Packaged:
    name: str
    config: BiDAStereoConfig
    recipe_config: str
    measured_epe: dict[int, float]  # EPE (px) of each regression clip when the file was made

    def bound(self, seed: int) -> float:
        """The bound tested: 7% above the measured EPE (the run is deterministic on a CPU)."""
        return round(1.07 * self.measured_epe[seed], 2)


#: The shipped files. bidastereo-compact (compact-photo, step 1200, with the edge refinement) was
#: measured on an AMD EPYC with avx512_bf16 on 2026-12-25 (the files before it: compact-general-stream
#: step 250, 7.473 and 2.584, measured on an Intel Xeon Skylake; compact-general step 500, 6.982
#: and 2.611; 0.2.0's file 6.345 and 2.965); bidastereo-fast (fast-10, step 1100, with the edge
#: refinement) on an AMD EPYC with avx512_bf16 on 2026-12-25 (the files before it: fast-9, step
#: 2400, 11.293 and 3.730; fast-8, step 2400, 10.714 and 3.548; fast-7, step 1200, 11.815 and 3.720;
#: fast-6, step 900, 10.902 and 4.136; fast-5, step 1800, 11.266 and 4.405; fast-4, step 1800, 10.761
#: and 4.371).
PACKAGED = {
    "bidastereo-compact": Packaged(
        "bidastereo-compact", BiDAStereoConfig.compact().with_refinement(), "compact+refinement",
        {TEST_SEED + 1000: 9.161, TEST_SEED + 1001: 2.381},
    ),
    "bidastereo-fast": Packaged(
        "bidastereo-fast", BiDAStereoConfig.fast().with_refinement(), "fast+refinement",
        {TEST_SEED + 1000: 11.710, TEST_SEED + 1001: 3.613},
    ),
}


@pytest.fixture(scope="module", params=sorted(PACKAGED))
def packaged(request) -> tuple[Packaged, StereoVideoModel]:
    entry = PACKAGED[request.param]
    return entry, StereoVideoModel.from_pretrained(entry.name, device="cpu")


@pytest.mark.parametrize("name", sorted(PACKAGED))
def test_the_packaged_model_loads_without_network(monkeypatch, name):
    def no_network(*args, **kwargs):
        raise AssertionError(f"{name} must not touch the network")

    monkeypatch.setattr(urllib.request, "urlopen", no_network)
    monkeypatch.setenv("BIDASTEREO_CACHE", "/nonexistent/cache")
    model = StereoVideoModel.from_pretrained(name, device="cpu")
    assert name in list_pretrained()
    assert model.config == PACKAGED[name].config
    assert model.raft is None and model.flow.name == "dis"
    assert model.recommended["iters"] > 0 and "window" in model.recommended
    assert model.metadata["recipe"]["config"] == PACKAGED[name].recipe_config
    assert model.metadata["steps_done"] == model.metadata["recipe"]["steps"]


def test_the_packaged_model_keeps_its_accuracy_on_held_out_clips(packaged):
    entry, model = packaged
    options = SceneOptions(height=128, width=160, frames=8)
    for seed, measured in entry.measured_epe.items():
        clip = generate_clip(seed, options)
        disparity = model.predict(clip.left, clip.right).disparity
        epe = sequence_metrics(disparity, clip.disparity, strict=True)["epe_mean"]
        assert epe < entry.bound(seed), f"{entry.name}: EPE {epe:.3f} px on regression clip {seed}, measured {measured}"


def test_bf16_keeps_the_packaged_models_accuracy_within_two_percent(packaged):
    """The issue's bound for reduced precision (docs/quality.md has bf16 on the benchmark's sets)."""
    entry, model = packaged
    clip = generate_clip(TEST_SEED + 1000, SceneOptions(height=128, width=160, frames=8))
    errors = {
        precision: sequence_metrics(model.predict(clip.left, clip.right, precision=precision).disparity,
                                    clip.disparity, strict=True)["epe_mean"]
        for precision in ("fp32", "bf16")
    }
    assert abs(errors["bf16"] - errors["fp32"]) <= 0.02 * errors["fp32"], (entry.name, errors)

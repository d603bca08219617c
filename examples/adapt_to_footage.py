"""Adapting a packaged model to your own footage, without ground truth, then saving it.

Run ``python examples/adapt_to_footage.py [OUT]``: a small synthetic clip stands in for your
frames (so the example needs no data); ``model.adapt`` fine-tunes a copy of ``bidastereo-fast``
on them for a few steps (a real run takes minutes: docs/adaptation.md), the scores that need no
ground truth are compared before and after, and the adapted weights are written to
``OUT/adapted.safetensors``, which ``bidastereo predict --checkpoint`` loads.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

from bidastereo import StereoVideoModel
from bidastereo.adaptation import AdaptOptions
from bidastereo.metrics import flow_consistency_from_frames, photometric_error
from bidastereo.training.synthetic import SceneOptions, generate_clip


def scores(model: StereoVideoModel, left: np.ndarray, right: np.ndarray) -> str:
    disparity = model.predict(left, right).disparity.numpy()
    error = photometric_error(left, right, disparity).mean  # grey levels: lower is better
    flicker = flow_consistency_from_frames(left, disparity).mean  # px between frames: lower is steadier
    return f"photometric error {error:.2f}, flicker {flicker:.3f} px"


def main(out: Path) -> None:
    clip = generate_clip(2_000_003, SceneOptions(height=64, width=128, frames=8))  # stands in for your footage
    model = StereoVideoModel.from_pretrained("bidastereo-fast", device="cpu")  # shipped: no download
    print("before:", scores(model, clip.left, clip.right))
    adapted = model.adapt(
        clip.left, clip.right, steps=4, crop=(64, 96), options=AdaptOptions(frames=3), folder=out / "run"
    )  # a run folder: checkpoints, train.log, and an exact resume if it is stopped
    print("after: ", scores(adapted, clip.left, clip.right))
    card = adapted.metadata["adaptation"]  # what the file will say about the run (never the frames)
    print(f"adapted for {card['steps']} steps on footage {card['footage']['sha256'][:12]}; the original is unchanged")
    path = adapted.save(out / "adapted.safetensors", overwrite=True)  # fp16, with the card; atomic
    print(f"wrote {path}")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp(prefix="bidastereo-adapt-")))

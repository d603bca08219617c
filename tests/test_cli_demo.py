"""``bidastereo demo``: the README's first command, wired end to end (on a small clip here; the
real quick-start clip takes minutes on a CPU and is run by hand on a fresh clone)."""

from __future__ import annotations

import numpy as np

from bidastereo.apps import cli
from bidastereo.training import synthetic
from bidastereo.io import read_npy_disparity


def test_demo_writes_clip_prediction_picture_and_scores(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(synthetic, "QUICK_START", synthetic.SceneOptions(height=64, width=96, frames=3))
    assert cli.main(["demo", str(tmp_path / "demo"), "--threads", "1"]) == 0
    out = capsys.readouterr().out
    assert "3 frames of 96x64" in out and "EPE" in out and "TEPE" in out
    assert len(list((tmp_path / "demo" / "clip" / "left").glob("*.png"))) == 3
    disparity = read_npy_disparity(tmp_path / "demo" / "prediction" / "disparity" / "frame_000002.npy")
    assert disparity.shape == (64, 96) and np.isfinite(disparity).all()
    assert (tmp_path / "demo" / "demo.png").is_file()
    # A second run refuses to overwrite the first one's files unless asked.
    assert cli.main(["demo", str(tmp_path / "demo"), "--threads", "1"]) == 2
    assert cli.main(["demo", str(tmp_path / "demo"), "--threads", "1", "--overwrite"]) == 0

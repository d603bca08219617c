"""The committed export cards are what ``benchmarks/quality.py --card-from`` makes of their reports."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def card_from(report: Path, card: Path) -> subprocess.CompletedProcess[str]:
    command = [sys.executable, str(ROOT / "benchmarks" / "quality.py"), "--card-from", str(report), "--card", str(card)]
    return subprocess.run(command, capture_output=True, text=True, timeout=120, cwd=ROOT)


def test_the_shipped_files_card_is_its_benchmark_report(tmp_path: Path):
    card = tmp_path / "card.json"
    result = card_from(RESULTS / "quality-general-stream-step250.json", card)
    assert result.returncode == 0, result.stderr
    made, committed = json.loads(card.read_text()), json.loads((RESULTS / "compact-general-stream-card.json").read_text())
    assert made["recommended"] == committed["recommended"]
    made["quality"].pop("benchmark"), committed["quality"].pop("benchmark")  # the command: not in older reports
    assert made["quality"] == committed["quality"]


@pytest.mark.parametrize(
    ("report", "message"),
    [
        ("quality-general-stream-step250-bf16.json", "no fp32 run"),
        ("quality-carry-state-stream-2-step260.json", "a --carry-state-both report"),
    ],
)
def test_a_report_that_cannot_make_a_card_is_refused(tmp_path: Path, report: str, message: str):
    result = card_from(RESULTS / report, tmp_path / "card.json")
    assert result.returncode != 0 and message in result.stderr
    assert not (tmp_path / "card.json").exists()

"""``exoworlds campaign`` as a user runs it: a real subprocess, its JSON and its figure."""

import json
import subprocess
import sys

import pytest

from exo_core.model.environments import PRESET_ORDER


def test_campaign_prints_the_reference_keys_and_draws_its_figure(tmp_path):
    figure = tmp_path / "campaign.png"
    out = subprocess.run(
        [sys.executable, "-m", "app.cli", "campaign", "--subjects", "1", "--seed", "2",
         "--json", "--plot", str(figure)],
        capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert list(data["success_rate"]) == list(PRESET_ORDER)
    assert data["confusion"]["labels"] == list(PRESET_ORDER)
    assert sum(map(sum, data["confusion"]["matrix"])) == len(PRESET_ORDER)
    assert set(data["emg_r"]) == set(PRESET_ORDER)
    assert all(0.9 <= r <= 1.0 for world in data["emg_r"].values() for r in world.values())
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert figure.stat().st_size > 50_000  # heat map, bars and sixteen panels of curves


def test_campaign_text_shows_table_iii_and_a_progress_bar():
    out = subprocess.run(
        [sys.executable, "-m", "app.cli", "campaign", "--subjects", "1", "--seed", "2"],
        capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "Table III" in out.stdout and "Confusion matrix" in out.stdout
    assert "#] 100.0 %" in out.stderr  # the progress bar, on stderr


@pytest.mark.parametrize(
    ("bad", "field"),
    [(["--subjects", "0"], "subjects"), (["--repeats", "-1"], "repeats"),
     (["--subjects", "x"], "subjects")],
)  # fmt: skip
def test_campaign_rejects_bad_arguments_with_the_reason(bad, field):
    out = subprocess.run(
        [sys.executable, "-m", "app.cli", "campaign", *bad],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 2
    assert "campaign" in out.stderr and field in out.stderr

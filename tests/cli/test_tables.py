"""``exoworlds tables`` and ``figure`` as a user runs them: a real subprocess."""

import json

import pytest

from exo_core.model.environments import PRESET_ORDER
from tests.support import exoworlds


def test_tables_json_uses_the_reference_keys():
    out = exoworlds("tables", "--body", "paper_fit", "--drag", "paper", "--json")
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert [row["environment"] for row in data["table1"]] == list(PRESET_ORDER)
    assert {"environment", "re", "cd"} <= set(data["table1"][0])
    assert len(data["table2"]) == 16
    assert {"joint", "environment", "gravity", "buoyancy", "drag"} <= set(data["table2"][0])
    water_hip = next(
        r for r in data["table2"] if (r["joint"], r["environment"]) == ("hip", "water")
    )
    assert water_hip["gravity"] == pytest.approx(12.88, abs=0.05)


def test_tables_text_shows_paper_beside_computed():
    out = exoworlds("tables")
    assert out.returncode == 0, out.stderr
    assert "Table I" in out.stdout and "Table II" in out.stdout
    assert "109800" in out.stdout  # the paper's Re for water, beside ours


@pytest.mark.parametrize("name", ["normal.mot", "subject01_walk1_ik.mot"])
def test_tables_with_reference_gait_file(opensim_dir, name):
    out = exoworlds("tables", "--gait", str(opensim_dir / name), "--json")
    assert out.returncode == 0, out.stderr
    assert len(json.loads(out.stdout)["table2"]) == 16


def test_bad_gait_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.mot"
    bad.write_text("endheader\ntime\thip_flexion_r\tknee_angle_r\n0\t1\tx\n")
    out = exoworlds("tables", "--gait", str(bad))
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    assert "line 3" in out.stderr


def test_speed_out_of_range_is_a_clear_error():
    out = exoworlds("tables", "--speed", "3")
    assert out.returncode == 2
    assert "speed_m_s" in out.stderr and "1.5" in out.stderr


def test_figure_gait_torques(tmp_path):
    path = tmp_path / "fig4.png"
    out = exoworlds("figure", "gait-torques", "--out", str(path))
    assert out.returncode == 0, out.stderr
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert path.stat().st_size > 50_000

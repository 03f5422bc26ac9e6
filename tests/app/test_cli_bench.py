"""``exoworlds bench tick`` prints the issue's keys, measured on the compiled tick."""

import json
import math
import subprocess
import sys


def test_bench_tick_reports_the_tick_beside_mujoco():
    out = subprocess.run(
        [sys.executable, "-m", "app.cli", "bench", "tick", "--json"],
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
    )
    result = json.loads(out.stdout)
    assert {"tick_median_us", "tick_p99_us", "mujoco_step_median_us", "ratio"} <= set(result)
    assert all(math.isfinite(v) and v > 0 for v in result.values())
    assert result["ratio"] == result["tick_median_us"] / result["mujoco_step_median_us"]
    assert result["tick_p99_us"] >= result["tick_median_us"]
    assert result["compiled_share"] == 1.0  # walking in water, nothing makes Python tick
    assert result["python_tick_median_us"] > result["tick_median_us"]
    assert {"paced_tick_median_us", "paced_mujoco_step_median_us"} <= set(result)

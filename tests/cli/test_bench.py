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
    assert {"paced_tick_median_us", "paced_mujoco_step_median_us"} <= set(result)


def test_bench_server_reports_the_rig_under_a_console_tab():
    """The keys a therapist's laptop is judged by (the figures themselves are the
    benchmark's, not this test's: a busy machine must not fail the suite)."""
    out = subprocess.run(
        [
            sys.executable, "-m", "app.cli", "bench", "server",
            "--browsers", "1", "--duration", "5", "--json",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout)
    keys = {
        "protective_stops", "protective_stops_host_stall", "protective_stops_other",
        "host_stalls", "degraded_episodes", "degraded_s", "late_ticks", "worst_stall_ms",
        "worst_tick_late_ms", "p99_tick_late_ms", "p999_tick_late_ms", "vm_steal_s",
        "estop_latency_ms", "estop_latency_ticks", "telemetry_hz", "viewer_hz", "rest_p99_ms",
    }  # fmt: skip
    assert keys <= set(result)
    stops = result["protective_stops"]
    assert stops == result["protective_stops_host_stall"] + result["protective_stops_other"]
    assert len(result["host_stalls"]) >= result["protective_stops_host_stall"]
    assert result["browsers"] == 1 and result["requests"] >= 1  # how many is the bench's figure
    assert result["estop_latency_ticks"] >= 1 and result["estop_latency_ms"] >= 0.0
    assert result["p999_tick_late_ms"] >= result["p99_tick_late_ms"] >= 0.0
    assert result["telemetry_hz"] > 0 and result["viewer_hz"] > 0
    assert set(result["rss_mb"]) == {"server", "rig", "browsers"}
    assert all(value > 0 for value in result["rss_mb"].values())

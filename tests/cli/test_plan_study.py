"""``exoworlds plan-study`` as a user runs it, in one process and on Dask clusters."""

import contextlib
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from distributed import Client, LocalCluster

import exo_core
from app.cli import plan_study
from exo_core.model.environments import PRESETS
from exo_core.study import design
from tests.support import free_port

SMALL = ["--worlds", "moon,mars,earth", "--subjects-range", "2:4:2", "--repeats-range", "1:2",
         "--campaigns", "4", "--seed", "3"]  # fmt: skip
SMALL_PLAN = design.StudyPlan(
    worlds=tuple(PRESETS[s] for s in ("moon", "mars", "earth")),
    subjects=(2, 4),
    repeats=(1, 2),
    pairs=(("moon", "mars"),),
    campaigns=4,
    seed=3,
)


def _cli(*args, timeout=300):
    return subprocess.run(
        [sys.executable, "-m", "app.cli", "plan-study", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.fixture(scope="module")
def in_process():
    out = _cli(*SMALL, "--in-process", "--json")
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_a_local_cluster_of_two_workers_gives_the_numbers_of_one_process():
    alone = design.run_plan(SMALL_PLAN, per_task=4)
    with (
        LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=None) as cluster,
        Client(cluster) as client,
    ):
        assert len(client.scheduler_info()["workers"]) == 2
        spread = plan_study.run_on_dask(SMALL_PLAN, client, per_task=1)  # 4 tasks on 2
    assert np.array_equal(spread.rejected, alone.rejected)
    assert spread.rejected.any() and not spread.rejected.all()  # a result that can differ


def test_plan_study_prints_json_and_draws_the_power_curves(in_process, tmp_path):
    data = in_process
    assert data["worlds"] == ["moon", "mars", "earth"]
    assert data["pairs"] == [["moon", "mars"]]
    assert data["tests"] == ["moon", "mars", "earth", "moon/mars"]
    assert [(d["subjects"], d["repeats"]) for d in data["designs"]] == [
        (2, 1), (2, 2), (4, 1), (4, 2),
    ]  # fmt: skip
    for d in data["designs"]:
        assert d["trials"] == d["subjects"] * d["repeats"] * 3
        assert 0.0 <= d["power_all"] <= min(d["power"].values())
        low, high = d["power_all_95ci"]
        assert low <= d["power_all"] <= high
    assert data["campaigns"] == 4 and data["target_power"] == 0.8
    figure = tmp_path / "power.png"
    out = _cli(*SMALL, "--in-process", "--plot", str(figure))
    assert out.returncode == 0, out.stderr
    assert "Power of a blind test of 3 worlds" in out.stdout
    assert "subjects" in out.stdout and "2 rep." in out.stdout
    reached = any(d["power_all"] >= data["target_power"] for d in data["designs"])
    assert ("Smallest design" if reached else "No design reaches") in out.stdout
    assert "campaigns        [" in out.stderr and "100.0 %" in out.stderr  # progress bar
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@contextlib.contextmanager
def dask_cluster_by_hand(workers: int, cwd: Path, pythonpath: Path | None = None):
    """The README's recipe for other machines, on this one: ``dask scheduler`` and a
    ``dask worker`` command with ``workers`` processes; yields the scheduler's address."""
    port = free_port()
    dask = Path(sys.executable).with_name("dask")
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, **({"PYTHONPATH": str(pythonpath)} if pythonpath else {})}
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "cwd": cwd}
    scheduler = subprocess.Popen(
        [dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
        **quiet,
    )
    worker = subprocess.Popen(
        [dask, "worker", address, "--nworkers", str(workers), "--nthreads", "1",
         "--no-dashboard"],
        env=env,
        **quiet,
    )  # fmt: skip
    try:
        with Client(address, timeout=60) as client:
            deadline = time.monotonic() + 120
            while len(client.scheduler_info()["workers"]) < workers:
                assert time.monotonic() < deadline, "the workers did not join"
                time.sleep(0.5)
        yield address
    finally:
        for process in (worker, scheduler):
            process.terminate()
            process.wait(timeout=30)


def test_workers_started_by_hand_give_the_numbers_of_one_process(in_process, tmp_path):
    with dask_cluster_by_hand(2, tmp_path) as address:
        out = _cli(*SMALL, "--scheduler", address, "--json")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout) == in_process


def test_workers_with_other_code_are_named_and_nothing_runs(tmp_path):
    # The worker imports exo_core from a copy with one line of the study changed, as a
    # machine with another version installed would.
    copy = tmp_path / "other" / "exo_core"
    shutil.copytree(Path(exo_core.__file__).parent, copy)
    edited = copy / "study" / "perception.py"
    edited.write_text(edited.read_text() + "\n# another version\n")
    with dask_cluster_by_hand(1, tmp_path, pythonpath=copy.parent) as address:
        with Client(address) as client:
            where = client.run(lambda: __import__("exo_core").__file__)
        assert all(path.startswith(str(copy)) for path in where.values()), where
        out = _cli(*SMALL, "--scheduler", address)
    assert out.returncode == 1
    assert "run other exoworlds code" in out.stderr and next(iter(where)) in out.stderr
    assert "Traceback" not in out.stderr


@pytest.mark.parametrize(
    ("bad", "said"),
    [
        (["--subjects-range", "5:2"], "subjects-range"),
        (["--repeats-range", "1-5"], "repeats-range"),
        (["--worlds", "water,pluto"], "unknown pluto"),
        (["--worlds", "water,olive_oil", "--pairs", "water:moon"], "pairs"),
        (["--target-power", "0"], "target-power"),
        (["--campaigns", "0"], "campaigns"),
        (["--alpha", "0.9"], "alpha"),
    ],
)
def test_bad_arguments_are_refused_with_the_reason(bad, said):
    out = _cli(*bad, "--in-process", timeout=60)
    assert out.returncode == 2, out.stderr
    assert "plan-study" in out.stderr and said in out.stderr


def test_a_scheduler_that_does_not_answer_is_one_line_and_exit_1():
    out = _cli(*SMALL, "--scheduler", f"tcp://127.0.0.1:{free_port()}", timeout=120)
    assert out.returncode == 1
    assert "plan-study: error: cannot reach the Dask scheduler at tcp://127.0.0.1:" in out.stderr
    assert "Traceback" not in out.stderr

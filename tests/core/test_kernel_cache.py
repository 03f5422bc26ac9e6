"""numba's cache of the compiled kernels never runs physics older than the source."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import exo_core

# The same walk on the compiled tick and on the Python objects: a kernel compiled from
# an older source would part from the objects, which always run the current one.
PROBE = """
import json
from exo_core.environments import PRESETS
from exo_core.rig import Rig
out = {}
for compiled in (True, False):
    rig = Rig(compiled=compiled)
    rig.set_world(PRESETS["jupiter"])
    rig.start_walking()
    for _ in range(300):
        rig.tick()
    out[str(compiled)] = {"ran_compiled": rig.ran_compiled, "gravity": rig.snapshot.gravity}
print(json.dumps(out))
"""


def _probe(root: Path) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", PROBE],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=root,
        env={"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin"},
    )
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout)


def test_editing_a_leaf_in_another_file_recompiles_the_tick_kernel(tmp_path):
    package = Path(exo_core.__file__).parent
    shutil.copytree(package, tmp_path / "exo_core", ignore=shutil.ignore_patterns("__pycache__"))
    before = _probe(tmp_path)
    assert before["True"]["ran_compiled"]
    assert before["True"]["gravity"] == before["False"]["gravity"]
    assert list((tmp_path / "exo_core" / "__pycache__").glob("tick_kernel*.nbi"))
    # The kernel (tick_kernel.py) inlines gravity from dynamics.py: double it there.
    dynamics = tmp_path / "exo_core" / "dynamics.py"
    source = dynamics.read_text()
    marker = "def gravity_scalar("
    assert source.count(marker) == 1
    head, tail = source.split(marker)
    body_end = tail.index("\n    return ")
    line_end = tail.index("\n", body_end + 1)
    returned = tail[body_end + len("\n    return ") : line_end]
    edited = f"\n    _g = ({returned})\n    return (2.0 * _g[0], 2.0 * _g[1])"
    dynamics.write_text(head + marker + tail[:body_end] + edited + tail[line_end:])
    after = _probe(tmp_path)
    assert after["True"]["ran_compiled"]
    assert after["False"]["gravity"] != before["False"]["gravity"]  # the edit changed it
    assert after["True"]["gravity"] == after["False"]["gravity"]  # and the kernel has it

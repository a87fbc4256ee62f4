"""Every example runs as a user would run it, with no learning iteration (the random trial,
the agent's setup from the env's task spec and the save): the examples stay in step with the
API. Learning itself is tested elsewhere."""
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted(p.name for p in (ROOT / "examples").glob("*.py"))
#: how to run an example without learning (default: ``--iterations 0``)
NO_LEARNING = {"inverted_pendulum.py": ["--budget", "0"]}


@pytest.mark.parametrize("name", EXAMPLES)
def test_example_runs_without_iterations(name, tmp_path):
    if name == "inverted_pendulum.py":
        pytest.importorskip("mujoco", reason="InvertedPendulum-v5 needs the mujoco extra")
    args = [sys.executable, str(ROOT / "examples" / name),
            *NO_LEARNING.get(name, ["--iterations", "0"])]
    help_text = subprocess.run([sys.executable, str(ROOT / "examples" / name), "--help"],
                               capture_output=True, text=True, timeout=120, check=True).stdout
    if "--out" in help_text:
        args += ["--out", str(tmp_path)]
    done = subprocess.run(args, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]


def test_cart_double_pendulum_example_resumes_from_its_checkpoint(tmp_path):
    """A second run with the same --out loads the saved agent instead of starting over (its
    random trial is not repeated)."""
    script = [sys.executable, str(ROOT / "examples" / "cart_double_pendulum.py"),
              "--iterations", "0", "--out", str(tmp_path)]
    first = subprocess.run(script, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert first.returncode == 0, first.stderr[-2000:]
    assert "resuming" not in first.stdout
    assert (tmp_path / "checkpoint.zip").exists()
    again = subprocess.run(script, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert again.returncode == 0, again.stderr[-2000:]
    assert "resuming from" in again.stdout and "0 iterations and 100 env steps done" in again.stdout

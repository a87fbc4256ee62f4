"""benchmarks/README.md names every benchmark script, and every committed output it points to
exists."""
import re
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def test_every_script_is_in_the_index():
    index = (BENCH / "README.md").read_text()
    missing = [p.name for p in sorted(BENCH.glob("*.py")) if f"`{p.name}`" not in index]
    assert not missing, f"benchmarks/README.md does not name {missing}"


def test_every_output_the_index_names_exists():
    index = (BENCH / "README.md").read_text()
    paths = re.findall(r"`((?:\.\./)?(?:results|docs)/[^`]*)`", index)
    assert len(paths) >= 8
    absent = [p for p in paths if not list(BENCH.glob(p))
              and not (BENCH / p).exists()]
    assert not absent, f"benchmarks/README.md names outputs that do not exist: {absent}"

"""The committed 40-iteration memory run (benchmarks/results/memory_s18.txt): its growth lines,
recomputed from its table, and the README's reading of them."""
import re
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import bench_memory  # noqa: E402

RECORD = ROOT / "benchmarks" / "results" / "memory_s18.txt"


def test_growth_lines_recompute_from_the_committed_table():
    table = bench_memory.read_table(RECORD)
    assert table.shape == (40, 6) and list(table[:, 0]) == list(range(1, 41))
    assert list(table[:, 1]) == [200 + 100 * i for i in range(40)]   # 100 steps a trial
    printed = re.search(r"from iteration 2 to 40: RSS ([+-][\d.]+) MB \(slope ([+-][\d.]+)",
                        RECORD.read_text())
    first, second = bench_memory.verdict(table)
    again = re.search(r"RSS ([+-][\d.]+) MB \(slope ([+-][\d.]+)", first)
    assert again.groups() == printed.groups()           # the script's own line, recomputed
    assert "from iteration 21 to 40" in second
    # the README's reading: the RSS rises until the data exceed the sparse GP's 300
    # pseudo-inputs, then stays flat while the data grow tenfold
    rss, peak = table[:, 4], table[:, 5]
    assert rss[3] > 2000 and abs(rss[-1] - rss[3]) < 10 and peak.max() == 2229.0
    slope = float(re.search(r"slope ([+-][\d.]+)", second).group(1))
    assert 0 <= slope < 0.5


def test_verdict_sees_a_leak():
    it = np.arange(1, 21, dtype=float)
    leak = np.column_stack([it, 100 * it, 0.01 * it, 0.01 * it, 500 + 20 * it, 500 + 20 * it])
    assert all("slope +20.00 MB/iteration" in line for line in bench_memory.verdict(leak))

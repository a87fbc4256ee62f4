"""The guided search's held-out ablation (``benchmarks/results/guided_ablation_s21/``) is what
``benchmarks/compare_revisions.py`` makes of the committed records: revision-1 GP runs there,
revision-2 runs in ``docs/reproduction_heldout/``, paired by seed."""
import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HERE = ROOT / "benchmarks" / "results" / "guided_ablation_s21"


def _compare_module():
    spec = importlib.util.spec_from_file_location("compare_revisions",
                                                  ROOT / "benchmarks" / "compare_revisions.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_summary_is_recomputed_from_the_committed_records():
    mod = _compare_module()
    a = mod.by_seed(str(HERE / "revision1.jsonl.gz"), "gp")
    b = mod.by_seed(str(ROOT / "docs" / "reproduction_heldout" / "results.jsonl.gz"), "gp")
    assert a and b
    assert {v["revision"] for v in a.values()} == {1}
    assert {v["revision"] for v in b.values()} == {2}
    body = [line for line in (HERE / "summary.txt").read_text().splitlines()
            if not line.startswith("#")]
    assert "\n".join(body) == mod.compare(a, b, ("revision 1", "revision 2"))

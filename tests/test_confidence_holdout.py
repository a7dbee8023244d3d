"""benchmarks/confidence_holdout.py reproduces its committed log (docs/evidence/hypotheses/confidence_holdout.log) from
the committed result JSONs at the thresholds of poserefine/refine/confidence.py; nothing is refined."""

from __future__ import annotations

import pytest

from tests.conftest import benchmark_module


@pytest.fixture(scope="module")
def holdout():
    with benchmark_module("confidence_holdout") as module:
        yield module


def test_committed_log_is_reproduced(holdout):
    log = holdout.EVIDENCE / "confidence_holdout.log"
    committed = [line for line in log.read_text().splitlines() if not line.startswith("# ")]
    assert holdout.report(holdout.FITTED, list(holdout.NEW), holdout.RERUN) == committed, (
        "rerun: python benchmarks/confidence_holdout.py --log docs/evidence/hypotheses/confidence_holdout.log")


def test_fitted_results_give_the_figures_of_their_commit(holdout):
    """large.json was written at 0.05 d (its flags: large.log's 4 of 8 caught); 0.04 d gives docs/results.md's 7 of 8,
    and the reconstructed rule picks 0.04 on it."""
    _, old = holdout.load(holdout.FITTED)
    assert len(old) == 180
    assert all(holdout.flag(r, *holdout.FITTED_MADE_WITH) == r.recorded for r in old)
    assert "flagged 10, wrong  8, caught  4" in holdout.score(old, *holdout.FITTED_MADE_WITH)
    assert "flagged 13, wrong  8, caught  7" in holdout.score(old, 0.75, 0.04)
    assert holdout.fit(old, 0.75) == 0.04

"""The paper matrix's claim verdicts, against hand-worked numbers."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers import load_benchmark

paper_matrix = load_benchmark("paper_matrix")


@pytest.mark.parametrize(
    ("ours", "theirs", "expected"),
    [
        ([0.8, 0.7, 0.9], [0.4, 0.3, 0.5], "holds"),  # 0.8 − 0.082 > 0.4 + 0.082
        ([0.4, 0.3, 0.5], [0.8, 0.7, 0.9], "does not hold"),
        ([0.6, 0.4, 0.8], [0.5, 0.4, 0.6], "within the seeds' spread"),  # 0.6 − 0.163 < 0.5 + 0.082
        ([0.8], [0.4, 0.3], "no verdict with one seed (difference +0.45)"),
        ([], [0.4], "not measured yet"),
    ],
)
def test_verdict(ours, theirs, expected):
    assert paper_matrix.verdict(ours, theirs) == expected


def test_claims_section_compares_with_the_best_rival_and_checks_the_belief_ratio():
    norms = {
        ("32", "DFBT-SAC (forecast)"): [0.8, 0.9],
        ("32", "DFBT-SAC(1)"): [0.4, 0.5],
        ("32", "BPQL"): [0.6, 0.7],  # the best rival, so "best method" is against BPQL
        ("32", "SAC on DFBT belief"): [0.1, 0.1],
        ("32", "SAC on recursive belief"): [],
    }
    errors = lambda l1: {1: {"model": l1[0]}, 32: {"model": l1[1]}}  # noqa: E731
    checks = {
        Path("dfbt-h32-u20000.pt"): {"kind": "dfbt", "errors": errors([0.3, 0.4])},
        Path("mlp-h32-u20000.pt"): {"kind": "recursive", "errors": errors([0.2, 0.9])},
    }
    text = "\n".join(paper_matrix.claims_section(norms, checks))
    assert "DFBT-SAC is the best method: **holds**. DFBT-SAC (forecast) 0.85 (2 of 3 seeds); BPQL 0.65" in text
    assert "N-step targets beat 1-step ones (DFBT-SAC against DFBT-SAC(1)): **holds**" in text
    assert "(SAC on the DFBT belief against SAC on the MLP belief): **not measured yet**" in text
    # 0.4 ≤ 0.5 × 0.9; growth 0.9 / 0.2 = 4.5 for the MLP, 0.4 / 0.3 = 1.3 for DFBT
    assert "the recursive MLP's: **holds** (0.400 against 0.900, 0.44×)" in text
    assert "L1@32 / L1@1 is 4.5 for the MLP and 1.3 for DFBT" in text

"""The normalisation ablation (paper Table 2): its cases and the table's mechanics."""

from __future__ import annotations

from zvec_core.ablation import VARIANTS, ablation_cases, run_ablation
from zvec_core.complete import IdentityCompleter


def test_ablation_mechanics_with_identity():
    cases = ablation_cases(3, seed=1, points=1500)
    for partial, ref in cases:
        assert 0.4 < len(partial) / len(ref) < 0.8
    table = run_ablation(IdentityCompleter(), cases)
    assert set(table) == set(VARIANTS)
    # the identity completer is frame-independent: every variant gives the same numbers
    for m in ("chamfer_l1", "emd"):
        vals = [table[v][m][0] for v in VARIANTS]
        assert max(vals) - min(vals) < 1e-9
        assert vals[0] > 0

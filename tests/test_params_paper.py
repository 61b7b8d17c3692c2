"""`psr params --preset paper`: PSR-VLA's parameter counts by shape evaluation (issue 3 item 7, issue 4)."""

from __future__ import annotations

import json

from psr_eval.programs import cli


def test_paper_preset_counts(capsys):
    assert cli.main(["params", "--preset", "paper", "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    groups = result["groups"]
    # The paper: a 1.17 B-parameter PSR encoder excluding pi0.5 (Sec. IV); we hold it to +-3%.
    assert abs(groups["psr_encoder"] / 1.17e9 - 1) <= 0.03
    assert groups["psr_decoder"] > 0 and groups["psr_injection"] > 0
    # pi0.5 base is unchanged underneath (fixtures/README: 3,353,433,872 parameters).
    pi05 = sum(v for k, v in groups.items() if not k.startswith("psr_"))
    assert pi05 == 3_353_433_872
    assert result["total"] == sum(groups.values())

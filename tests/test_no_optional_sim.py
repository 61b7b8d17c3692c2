"""MuJoCo is a hard dependency: no test may skip when it is missing or broken (issue 12 item 6)."""

from __future__ import annotations

import pathlib
import re


def test_no_test_skips_on_a_missing_mujoco():
    tests = pathlib.Path(__file__).resolve().parent
    bad = [p.name for p in tests.glob("test_*.py")
           if re.search(r"importorskip\(\s*['\"]mujoco", p.read_text())]
    assert not bad, f"tests that would silently skip without MuJoCo: {bad}"

"""`make audit`'s verdict on pip-audit's report: a vulnerability fails, an unreachable
database is said in words (pip-audit itself calls that "No known vulnerabilities found")."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def audit() -> ModuleType:
    spec = importlib.util.spec_from_file_location("ci_audit", ROOT / ".ci" / "audit.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _skipped(name: str) -> dict[str, Any]:
    return {"name": name, "skip_reason": f"Dependency not found on PyPI: {name}"}


def test_a_known_vulnerability_fails_and_is_named(audit: ModuleType) -> None:
    report = {
        "dependencies": [
            {"name": "numpy", "version": "2.4.6", "vulns": []},
            {
                "name": "h11",
                "version": "0.14.0",
                "vulns": [{"id": "GHSA-vqfr-h8mv-ghfj", "fix_versions": ["0.16.0"]}],
            },
            _skipped("cell-controller"),
        ],
        "fixes": [],
    }
    status, verdict = audit.classify(report)
    assert status == audit.VULNERABLE == 1
    assert "h11 0.14.0: GHSA-vqfr-h8mv-ghfj (fixed in 0.16.0)" in verdict


def test_a_database_that_answered_for_nobody_is_not_a_pass(audit: ModuleType) -> None:
    report = {"dependencies": [_skipped("numpy"), _skipped("fastapi")], "fixes": []}
    status, verdict = audit.classify(report)
    assert status == audit.UNAUDITED
    assert "cannot be reached" in verdict and "none of the 2" in verdict


def test_a_clean_audit_passes_and_counts_what_it_skipped(audit: ModuleType) -> None:
    report = {
        "dependencies": [{"name": "numpy", "version": "2.4.6", "vulns": []}, _skipped("x")],
        "fixes": [],
    }
    status, verdict = audit.classify(report)
    assert status == audit.OK == 0
    assert "1 packages audited, no known vulnerability; 1 not audited" in verdict


def test_ci_passes_an_unreachable_database_only_saying_so(
    audit: ModuleType, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(audit, "run_audit", lambda: (audit.UNAUDITED, "unreachable"))
    assert audit.main([]) == audit.UNAUDITED
    assert audit.main(["--allow-unreachable"]) == 0
    assert "NOT a pass" in capsys.readouterr().out
    monkeypatch.setattr(audit, "run_audit", lambda: (audit.VULNERABLE, "h11"))
    assert audit.main(["--allow-unreachable"]) == audit.VULNERABLE

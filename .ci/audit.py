"""`make audit`: pip-audit over the installed environment, with a verdict an operator can read.

pip-audit asks a vulnerability database (PyPI's JSON API by default) about every installed
distribution. Where that database cannot be reached, pip-audit still exits 0 and says "No
known vulnerabilities found", having skipped every package; this script says instead that
nothing was audited. Exit status:

- 0: every package it could look up is free of known vulnerabilities (or, with
  ``--allow-unreachable``, the database could not be reached: said on stdout);
- 1: a known vulnerability was found (each listed with its fix versions);
- 3: the database could not be reached, or pip-audit failed, so nothing was audited.

Usage: ``python .ci/audit.py [--allow-unreachable]`` (with the venv's python).
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

OK, VULNERABLE, UNAUDITED = 0, 1, 3


def classify(report: dict[str, Any]) -> tuple[int, str]:
    """The verdict on a pip-audit JSON report: (exit status, one paragraph)."""
    deps = report.get("dependencies", [])
    audited = [d for d in deps if "skip_reason" not in d]
    skipped = [d for d in deps if "skip_reason" in d]
    found = [(d, v) for d in audited for v in d.get("vulns", [])]
    if found:
        lines = [
            f"  {d['name']} {d.get('version', '?')}: {v.get('id', '?')}"
            f" (fixed in {', '.join(v.get('fix_versions') or []) or 'no release yet'})"
            for d, v in found
        ]
        return VULNERABLE, (
            f"pip-audit: {len(found)} known vulnerabilities in {len(audited)} audited "
            "packages:\n" + "\n".join(lines)
        )
    if not audited:
        return UNAUDITED, (
            f"pip-audit: its vulnerability database cannot be reached from here: none of "
            f"the {len(deps)} installed packages was audited (first: "
            f"{skipped[0]['skip_reason'] if skipped else 'no packages'})"
        )
    note = f"; {len(skipped)} not audited (not on PyPI)" if skipped else ""
    return OK, f"pip-audit: {len(audited)} packages audited, no known vulnerability{note}"


def run_audit() -> tuple[int, str]:
    """Run pip-audit on this interpreter's environment; (exit status, verdict)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "audit.json"
        cmd = [sys.executable, "-m", "pip_audit", "--skip-editable", "--progress-spinner",
               "off", "--timeout", "15", "--format", "json", "--output", str(out)]  # fmt: skip
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        except subprocess.TimeoutExpired:
            return UNAUDITED, "pip-audit: no answer within 600 s: nothing was audited"
        try:
            report = json.loads(out.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            tail = " / ".join((proc.stderr or proc.stdout).strip().splitlines()[-3:])
            return UNAUDITED, (
                f"pip-audit: failed (exit {proc.returncode}) before it could report, most "
                f"likely its database is unreachable: {tail or 'no output'}"
            )
    return classify(report)


def main(argv: list[str]) -> int:
    status, verdict = run_audit()
    print(verdict, flush=True)
    if status == UNAUDITED and "--allow-unreachable" in argv:
        print("pip-audit: NOT a pass: the dependencies were not audited in this run")
        return OK
    return status


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

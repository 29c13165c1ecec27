"""The architecture's import rules (pyproject.toml ``[tool.importlinter]``, docs/architecture.md) hold."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _lint_imports() -> list[str]:
    exe = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))
    return [exe]


def test_import_contracts_are_kept():
    proc = subprocess.run(_lint_imports(), cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert "0 broken" in proc.stdout, proc.stdout[-4000:]


def test_contracts_cover_the_design_rules():
    import tomllib

    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    forbidden = {tuple(c["source_modules"]): set(c["forbidden_modules"])
                 for c in cfg["contracts"] if c["type"] == "forbidden"}
    assert {"sim", "evaluation"} <= forbidden[("sewerdrone", "onboard", "groundstation")]
    assert {"onboard", "groundstation", "evaluation"} <= forbidden[("sim",)]
    independent = [set(c["modules"]) for c in cfg["contracts"] if c["type"] == "independence"]
    assert {"onboard.detection", "onboard.descent"} in independent

"""The dependency direction of the code (pyproject.toml [tool.importlinter]): core ← sim ←
{retarget | learn} ← store ← studio ← {api | workers} ← commands ← cli. import-linter checks
every import statement, function-level ones included (the second test shows it on a tiny
package of its own, so a green first test means something)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

from tests.helpers.server import REPO

LINT = str(Path(sys.executable).parent / "lint-imports")


def test_no_module_imports_from_a_layer_above_its_own():
    proc = subprocess.run([LINT, "--no-cache"], cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert "1 kept, 0 broken" in proc.stdout


def test_the_checker_sees_an_import_hidden_in_a_function(tmp_path):
    package = tmp_path / "probe"
    (package / "low").mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "low" / "__init__.py").write_text(textwrap.dedent("""
        def reach_up():
            from probe.high import thing  # the kind of import that hid our cycles
            return thing
    """))
    (package / "high.py").write_text("thing = 1\n")
    (tmp_path / ".importlinter").write_text(textwrap.dedent("""
        [importlinter]
        root_package = probe

        [importlinter:contract:layers]
        name = probe layers
        type = layers
        layers =
            probe.high
            probe.low
    """))
    proc = subprocess.run([LINT, "--no-cache"], cwd=tmp_path, capture_output=True, text=True,
                          timeout=120, env={**os.environ, "PYTHONPATH": str(tmp_path)})
    assert proc.returncode != 0
    assert "probe.low -> probe.high" in proc.stdout

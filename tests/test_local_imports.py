"""The function-local import check (scripts/check_local_imports.py, run by `make lint`) can fail, allows
only what it says (optional heavy dependencies, the CLI, `# lazy:` lines), and the package passes it."""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))

import check_local_imports  # noqa: E402

SOURCE = """\
import json


def ok():
    import ompl.base  # an optional heavy dependency
    from rerun import Scalars
    from vertiplan.viz import RerunLogger  # lazy: imports rerun
    return json, ompl, Scalars, RerunLogger


class C:
    def bad(self):
        from vertiplan.terrain import generate
        import numpy as np, ray

        return generate, np, ray
"""


def test_the_check_finds_a_function_local_import_and_allows_the_exceptions(tmp_path):
    f = tmp_path / "m.py"
    f.write_text(SOURCE)
    assert check_local_imports.offenders(f, "pkg/m.py") == [
        "pkg/m.py:13: import vertiplan.terrain inside C.bad()",
        "pkg/m.py:14: import numpy, ray inside C.bad()",  # one statement: ray alone would pass
    ]
    assert check_local_imports.offenders(f, "vertiplan/cli/m.py") == []  # the CLI imports lazily
    assert check_local_imports.main([str(f)]) == 1


def test_the_package_has_no_function_local_import_but_the_allowed_ones(capsys):
    assert check_local_imports.main([]) == 0, capsys.readouterr().out

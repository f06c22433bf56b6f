"""Source-structure rules, read with ``ast`` (nothing imported): no function in ``roughtorch/`` over
:data:`MAX_LINES` lines (``end_lineno - lineno + 1``, the docstring counted) without a stated reason, a
``# long: <reason>`` comment on the line above its ``def``."""
from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "roughtorch"
MAX_LINES = 80


def long_functions_without_reason(root: Path = PACKAGE) -> list[str]:
    out = []
    for path in sorted(root.rglob("*.py")):
        lines = path.read_text(encoding="utf-8").split("\n")
        for node in ast.walk(ast.parse("\n".join(lines))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                above = lines[node.lineno - 2].strip() if node.lineno >= 2 else ""
                if n > MAX_LINES and not (above.startswith("# long:") and len(above) > len("# long:") + 10):
                    out.append(f"{path.relative_to(root.parent)}:{node.lineno} {node.name} ({n} lines)")
    return out


def test_finder_sees_a_long_function(tmp_path):
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_LINES))
    (tmp_path / "a.py").write_text(f"def f():\n{body}\n\n\n# long: a planted reason that is long enough\n"
                                   f"def g():\n{body}\n\n\ndef h():\n    return 1\n")
    assert long_functions_without_reason(tmp_path) == [f"{tmp_path.name}/a.py:1 f ({MAX_LINES + 1} lines)"]


def test_no_long_function_without_a_reason():
    assert long_functions_without_reason() == []

"""The code stays readable: no function of the library or the CLI runs over 60 lines of code (its signature and
body, the docstring left out: documentation is not what makes a function hard to read)."""

import ast

from tests.conftest import REPO

MAX_LINES = 60


def function_lengths() -> dict[str, int]:
    """``path:line name`` -> lines of every function in ``poserefine/`` and ``cli/``, the docstring left out."""
    lengths = {}
    for path in sorted([*(REPO / "poserefine").rglob("*.py"), *(REPO / "cli").glob("*.py")]):
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            first = node.body[0]
            docstring = isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) \
                and isinstance(first.value.value, str)
            doc_lines = first.end_lineno - first.lineno + 1 if docstring else 0
            lengths[f"{path.relative_to(REPO)}:{node.lineno} {node.name}"] = \
                node.end_lineno - node.lineno + 1 - doc_lines
    return lengths


def test_no_function_runs_over_60_lines():
    long = {name: n for name, n in function_lengths().items() if n > MAX_LINES}
    assert not long, long


def test_the_count_leaves_out_only_the_docstring(tmp_path, monkeypatch):
    import tests.test_code_shape as shape

    (tmp_path / "poserefine").mkdir()
    (tmp_path / "cli").mkdir()
    body = "\n".join(f"    x{i} = {i}" for i in range(5))
    (tmp_path / "poserefine" / "m.py").write_text(f'def f():\n    """One\n    two."""\n{body}\n')
    monkeypatch.setattr(shape, "REPO", tmp_path)
    assert shape.function_lengths() == {"poserefine/m.py:1 f": 6}  # the def line and five statements

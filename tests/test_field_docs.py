"""Every field of a public dataclass (configs, contracts, results) has a one-line docstring under it: that text is
what `--help` prints for the options (`endo3r.options.options_help`) and what a reader of the contract sees."""

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _undocumented(source: str, where: str) -> list[str]:
    """`<where>:<line> Class.field` of every public dataclass field in `source` without a docstring."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, ast.ClassDef) or node.name.startswith("_"):
            continue
        if not any(ast.unparse(d).split("(")[0].endswith("dataclass") for d in node.decorator_list):
            continue
        for i, st in enumerate(node.body):
            if not (isinstance(st, ast.AnnAssign) and isinstance(st.target, ast.Name)):
                continue
            if st.target.id.startswith("_") or "ClassVar" in ast.unparse(st.annotation):
                continue
            nxt = node.body[i + 1] if i + 1 < len(node.body) else None
            documented = isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
            if not (documented and isinstance(nxt.value.value, str) and nxt.value.value.strip()):
                out.append(f"{where}:{st.lineno} {node.name}.{st.target.id}")
    return out


def test_every_public_dataclass_field_has_a_docstring():
    files = [p for pkg in ("endo3r", "pipeline", "stages") for p in sorted((REPO / pkg).rglob("*.py"))]
    assert len(files) > 50
    missing = [m for p in files for m in _undocumented(p.read_text(), str(p.relative_to(REPO)))]
    assert missing == []


def test_the_check_catches_a_field_without_one():
    source = "from dataclasses import dataclass\n\n\n@dataclass\nclass P:\n    a: int = 1\n    b: int = 2\n    'B.'\n"
    assert _undocumented(source, "probe.py") == ["probe.py:6 P.a"]

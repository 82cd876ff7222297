"""The house rules of the source tree, checked by reading it (docs/design.md, "Package layout"): short functions,
no machine paths, no references to documents the repo does not hold, dependencies that point one way."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src" / "threedeg"
MAX_FUNCTION_LINES = 80


def _python_files(*folders: str) -> list[Path]:
    return sorted(p for folder in folders for p in (ROOT / folder).rglob("*.py") if "__pycache__" not in p.parts)


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imported_modules(path: Path, known: set[str]) -> set[str]:
    """Every threedeg module ``path`` imports, at module level or inside a function (both make a circle)."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            # `from pkg import mod` imports the module pkg.mod when there is one.
            targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in known else base for alias in node.names]
        else:
            continue
        for target in targets:
            while target and target not in known:
                target = target.rpartition(".")[0]
            if target and target != name:
                found.add(target)
    return found


def _is_package_of(a: str, b: str) -> bool:
    return b.startswith(a + ".")


def test_no_function_in_src_is_longer_than_80_lines():
    long = []
    for path in _python_files("src"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                if length > MAX_FUNCTION_LINES:
                    long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({length} lines)")
    assert not long, "split these into named steps:\n" + "\n".join(long)


def test_no_absolute_path_of_a_machine_in_the_tree():
    pattern = re.compile(r"(?<![\w.~])/(work|home|Users|root)/")
    hits = [
        f"{path.relative_to(ROOT)}:{number}"
        for path in _python_files("src", "benchmarks", "tests")
        for number, line in enumerate(path.read_text().splitlines(), 1)
        if pattern.search(line)
    ]
    for doc in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted(SRC.rglob("MODEL_CARD.md"))]:
        hits += [f"{doc.relative_to(ROOT)}:{n}" for n, line in enumerate(doc.read_text().splitlines(), 1)
                 if pattern.search(line)]
    assert not hits, "machine paths (use threedeg.sim.data_root() or an option):\n" + "\n".join(hits)


def _design_sections() -> set[str]:
    text = (ROOT / "docs" / "design.md").read_text()
    return {line.lstrip("#").strip().lower() for line in text.splitlines() if line.startswith("#")}


def _text_files() -> list[Path]:
    docs = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted(SRC.rglob("MODEL_CARD.md"))]
    return [*_python_files("src", "benchmarks", "tests"), *docs]


def test_every_design_reference_names_a_section_that_exists():
    sections = _design_sections()
    # `docs/design.md, "Section"`, `docs/design.md ("Section")` or `docs/design.md, 'Section'`, across a line break too.
    reference = re.compile(r"""docs/design\.md\)?,?\s*\(?\s*["']([^"'\n]+)["']""")
    missing, outside = [], []
    for path in _text_files():
        if path == Path(__file__).resolve():  # its own patterns
            continue
        text = path.read_text()
        if re.search(r"\bDESIGN\.md", text):
            outside.append(str(path.relative_to(ROOT)))
        for match in reference.finditer(text):
            if match.group(1) and match.group(1).lower() not in sections:
                missing.append(f"{path.relative_to(ROOT)}: {match.group(1)!r}")
    assert not outside, "references to a DESIGN.md outside the repo:\n" + "\n".join(outside)
    assert not missing, "docs/design.md has no such section:\n" + "\n".join(missing)


def test_no_import_circle_among_threedeg_modules():
    paths = {_module_name(p): p for p in _python_files("src")}
    known = set(paths)
    graph = {name: _imported_modules(path, known) for name, path in paths.items()}
    # A package's __init__ re-exporting its modules is not a circle with them.
    graph = {a: {b for b in deps if not _is_package_of(a, b) and not _is_package_of(b, a)} for a, deps in graph.items()}
    circles = []
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                circles.append(" → ".join([*stack[stack.index(nxt):], nxt]))
            elif nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node)
    assert not circles, "import circles:\n" + "\n".join(circles)

"""The house rules of the repository's layout (docs/architecture.md "Where each lapclip.X lives").

Rooms, lowest first: ``systems`` and ``models`` (the stages, and what the diagram loads), ``diagrams``
(the diagram builders), ``diagrams.experiments`` (science and data tools), ``diagrams.cli`` (the
commands). Imports go downwards only, counting the imports inside functions too; no module imports
itself through a cycle; LeafSystems live under ``systems/``.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {"systems": "lapclip.systems", "diagrams": "lapclip.diagrams", "models": "lapclip.models"}
# (room, rank): a module may import from rooms of its own rank or lower.
ROOMS = (("lapclip.diagrams.cli", 3), ("lapclip.diagrams.experiments", 2), ("lapclip.diagrams", 1),
         ("lapclip.systems", 0), ("lapclip.models", 0))


def _modules() -> dict[str, Path]:
    mods = {}
    for folder, package in FOLDERS.items():
        for path in (ROOT / folder).rglob("*.py"):
            parts = list(path.relative_to(ROOT / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join([package, *parts])] = path
    return mods


MODULES = _modules()


def _resolve(name: str) -> str | None:
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(module: str, path: Path) -> set[str]:
    """Every lapclip module that ``module`` imports, at the top or inside functions."""
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[:len(package) - node.level + 1] + ([node.module] if node.module else []))
            names = [base] + [f"{base}.{a.name}" for a in node.names]
        for name in names:
            target = _resolve(name) if name.startswith("lapclip.") else None
            if target and target != module:
                found.add(target)
    return found


GRAPH = {m: _imports(m, p) for m, p in MODULES.items()}


def _rank(module: str) -> tuple[str, int]:
    return next((room, rank) for room, rank in ROOMS if module == room or module.startswith(room + "."))


def test_imports_go_downwards_only():
    wrong = [f"{a} -> {b}" for a, targets in GRAPH.items() for b in targets if _rank(b)[1] > _rank(a)[1]]
    assert not wrong, "imports against the rooms' order:\n" + "\n".join(sorted(wrong))


def test_no_import_cycles():
    index, low, stack, on_stack, cycles = {}, {}, [], set(), []

    def visit(v):  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in GRAPH[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in GRAPH:
        if v not in index:
            visit(v)
    assert not cycles, f"import cycles: {cycles}"


def test_the_checker_sees_imports_inside_functions_and_relative_ones(tmp_path):
    """The graph is only as good as its parser: a lazy and a relative import are both found."""
    f = tmp_path / "m.py"
    f.write_text("def f():\n    from lapclip.systems.types import Cloud\n"
                 "from .config import LocalizerConfig\n")
    assert _imports("lapclip.systems.localizer.m", f) == {"lapclip.systems.types",
                                                          "lapclip.systems.localizer.config"}


def test_leaf_systems_live_under_systems():
    defined = []
    for module, path in MODULES.items():
        if module.startswith("lapclip.systems."):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ClassDef) and any("LeafSystem" in ast.unparse(b) for b in node.bases):
                defined.append(f"{path.relative_to(ROOT)}: {node.name}")
    assert not defined, f"LeafSystems outside systems/: {defined}"


def _product_files():
    for folder in ("systems", "diagrams", "models", "tests", "notebooks", "docs"):
        for path in sorted((ROOT / folder).rglob("*")):
            if path.suffix in (".py", ".md", ".yaml", ".ipynb") and "__pycache__" not in path.parts:
                yield path
    for name in ("README.md", "Makefile", "pyproject.toml"):
        yield ROOT / name


def test_no_python_file_over_500_lines():
    long = {str(p.relative_to(ROOT)): n for p in _product_files() if p.suffix == ".py"
            if (n := len(p.read_text().splitlines())) > 500}
    assert not long, f"split these files (lines): {long}"


# The product speaks of itself: its history is `git log`. (This file spells the patterns in pieces.)
NARRATION = re.compile("|".join([
    r"\b" + "sess" + r"ions?\b",
    r"\bthe " + "lead" + r"\b",
    r"\b" + "iss" + r"ues? #?\d+",
    r"\b(first|second|third|fourth|fifth|sixth|seventh|eighth|ninth|tenth|eleventh|twelfth|\d+(st|nd|rd|th))"
    r" (" + "rou" + r"nd|sprint)s?\b",
    r"\b" + "rou" + r"nds? \d+ of work",
]), re.IGNORECASE)
# Notes that live outside the repository, cited without a path into it (docs/... is inside).
EXTERNAL_DOCS = re.compile(r"(?<![\w/.-])(" + "|".join([
    "kirurc-" + "digest", "panda-" + "limits", "rcm-" + "math", "stack-" + "notes", "hardware-" + "notes",
    r"shared/(seed|design|reference)"]) + r")")
SHARED = re.compile(r"shared/(seed|design|reference|style)/")
# Code cites the architecture page by its path; Markdown pages beside it link to it relatively.
BARE_ARCHITECTURE = re.compile(r"(?<![\w/.-])architecture\.md")


@pytest.mark.parametrize("rule", ["narration", "external"])
def test_files_speak_of_the_product_and_cite_the_repository(rule):
    bad = []
    for path in _product_files():
        if path == Path(__file__).resolve():
            continue
        for i, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            if rule == "narration" and NARRATION.search(line):
                bad.append(f"{path.relative_to(ROOT)}:{i}: {line.strip()[:100]}")
            # Markdown pages under docs/ link to their neighbours relatively (panda-limits.md is docs/reference's).
            in_docs = path.suffix == ".md" and ROOT / "docs" in path.parents
            if rule == "external" and ((not in_docs and (EXTERNAL_DOCS.search(line) or BARE_ARCHITECTURE.search(line)))
                                       or SHARED.search(line)):
                bad.append(f"{path.relative_to(ROOT)}:{i}: {line.strip()[:100]}")
    assert not bad, f"{len(bad)} lines:\n" + "\n".join(bad[:40])


def test_the_text_rules_catch_what_they_are_for():
    for text in ("chosen in the ninth " + "round", "as the " + "lead" + " wired it", "see " + "iss" + "ue 12",
                 "a long " + "sess" + "ion"):
        assert NARRATION.search(text), text
    for text in ("a clip round the vessel", "the leading edge", "the issue is the noise", "3 rounds of IK"):
        assert not NARRATION.search(text), text
    assert EXTERNAL_DOCS.search("(" + "panda-" + "limits.md)")
    assert not EXTERNAL_DOCS.search("(docs/reference/" + "panda-" + "limits.md)")
    assert BARE_ARCHITECTURE.search(" " + "architecture" + ".md") and not BARE_ARCHITECTURE.search("docs/arch" +
                                                                                                   "itecture.md")


def test_every_package_folder_is_a_listed_package():
    """Each folder of modules has an __init__.py and is in pyproject's package list (a plain install needs both)."""
    listed = set(re.findall(r'"(lapclip\.[\w.]+)"', (ROOT / "pyproject.toml").read_text().split("packages = [")[1]
                            .split("]")[0]))
    folders = {p.parent for m, p in MODULES.items()}
    missing = [str(f.relative_to(ROOT)) for f in sorted(folders) if not (f / "__init__.py").exists()]
    assert not missing, f"folders without __init__.py: {missing}"
    packages = {m for m, p in MODULES.items() if p.name == "__init__.py"}
    assert packages == listed, (sorted(packages - listed), sorted(listed - packages))

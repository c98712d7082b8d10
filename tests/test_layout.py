"""The package's layout as the README describes it, and who may speak to OpenCASCADE.

In:  the source tree under prep/ (read as text; nothing is imported) and README.md's
     "Layout" table.
Out: assertions: every module is in the table and every row names something that exists;
     only prep/kernel/ imports OCP (or cadquery); prep/mesh/ imports neither the kernel nor
     OCP; tessellation does not import mesh healing; no import cycle between the CLI modules.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PREP = REPO / "prep"


def _modules() -> list[Path]:
    return sorted(p for p in PREP.rglob("*.py") if "__pycache__" not in p.parts)


def _imports(path: Path) -> set[str]:
    """Absolute names of every module `path` imports, at any depth of the file."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    pkg = ".".join(path.relative_to(REPO).with_suffix("").parts[:-1])
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")[: len(pkg.split(".")) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)
    return out


def _layout_rows() -> list[str]:
    text = (REPO / "README.md").read_text(encoding="utf-8")
    section = text.split("## Layout", 1)[1].split("\n## ", 1)[0]
    rows = []
    for line in section.splitlines():
        cells = line.split("|")
        if len(cells) > 2 and "`" in cells[1]:
            rows.extend(re.findall(r"`([^`]+)`", cells[1]))
    return rows


def test_readme_layout_table_matches_the_tree():
    rows = _layout_rows()
    assert rows, "README.md has no Layout table"
    for row in rows:
        assert (REPO / row).exists(), f"README's Layout names {row}, which does not exist"
    listed = set(rows)
    for mod in _modules():
        rel = mod.relative_to(REPO).as_posix()
        if mod.name == "__init__.py":
            rel = mod.parent.relative_to(REPO).as_posix() + "/"
            if rel == "prep/" or any(r.startswith(rel) for r in listed):
                continue  # a package whose modules are listed
        folders = {r for r in listed if r.endswith("/")}
        assert rel in listed or any(rel.startswith(f) for f in folders - {"prep/"}), \
            f"{rel} is not in README.md's Layout table"


def test_only_the_kernel_speaks_occt():
    for mod in _modules():
        rel = mod.relative_to(PREP).as_posix()
        occt = {m for m in _imports(mod) if m.split(".")[0] in ("OCP", "cadquery")}
        if rel.startswith("kernel/"):
            continue
        assert not occt, f"prep/{rel} imports {sorted(occt)}; only prep/kernel/ may"


def test_mesh_stages_are_numpy_only():
    for mod in (PREP / "mesh").glob("*.py"):
        bad = {m for m in _imports(mod) if m.startswith("prep.kernel") or m.split(".")[0] == "OCP"}
        assert not bad, f"prep/mesh/{mod.name} imports {sorted(bad)}"


def test_tessellation_does_not_import_mesh_healing():
    assert not {m for m in _imports(PREP / "kernel" / "tessellate.py") if m.startswith("prep.mesh.heal")}


def test_kernel_formats_imports_no_occt():
    # The batch's parent finds and sniffs its inputs with it, without loading OCCT.
    assert not {m for m in _imports(PREP / "kernel" / "formats.py") if m.split(".")[0] == "OCP"}


def test_no_cli_import_cycle():
    render_cli = _imports(PREP / "render" / "cli.py")
    assert not {m for m in render_cli if m == "prep.cli" or m.startswith("prep.cli.")}

"""House rules of the macif source tree, checked by ``tests/test_house.py`` (and runnable alone).

* no function in ``src/macif`` longer than :data:`MAX_FUNCTION_LINES` lines of code (body lines
  that are not blank, comments or the docstring);
* no import cycle among macif modules, imports inside functions included;
* no module imports another module's private name (a ``_..._kernel`` module's functions may be
  imported by the module that calls it; private modules themselves, such as ``_validation``, are
  fine);
* outside the CLI, macif modules are imported at the top of a module; only the numba kernels
  are imported inside functions;
* every module imports only its own layer or lower ones (:data:`LAYERS`, the table of
  ``docs/architecture.md``);
* every document the code cites (``docs/*.md``) exists, and no file outside the repository
  (``ALGORITHMS.md``, ``DESIGN.md``, ``paper/...``) is cited.

Run ``python benchmarks/house_checks.py`` to print every violation (exit status 1 if any).
"""

from __future__ import annotations

import ast
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "src" / "macif"
MAX_FUNCTION_LINES = 80
#: Files the package must not cite: they are not shipped with it.
EXTERNAL_DOCS = re.compile(
    r"ALGORITHMS(?:\.md)?\b|DESIGN\.md|STYLE\.md|ECOSYSTEM\.md|MACiF-paper\.md|spec §|paper/"
)
#: The layers of docs/architecture.md: a module imports only its own layer or lower ones.
LAYERS: dict[str, int] = {
    **dict.fromkeys(
        ["errors", "_typing", "_version", "_atomic", "_validation", "_arrays", "_interrupts", "_scalar", "_jit",
         "_seeds", "_plotting", "robust", "table", "cloud", "sections", "parallel"],
        0,
    ),
    **dict.fromkeys(["geometry", "_geometry_kernel", "fit", "io"], 1),
    **dict.fromkeys(["isolation", "_isolation_kernel", "continuity", "_continuity_kernel"], 2),
    **dict.fromkeys(["stem", "segmentation", "simulate"], 3),
    **dict.fromkeys(
        ["inventory", "pipeline", "outputs", "report", "figures", "evaluate", "comparison"], 4
    ),
    **dict.fromkeys(["tiles", "batch"], 5),
    **dict.fromkeys(["", "cli", "__main__"], 6),
}
CITED_DOC = re.compile(r"docs/[\w./-]+\.md")


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _code_lines(node: ast.AST, source_lines: list[str]) -> int:
    """Lines of code of a function body: not blank, not a comment, not the docstring."""
    body = node.body  # type: ignore[attr-defined]
    skip: set[int] = set()
    first = body[0]
    if (
        isinstance(first, ast.Expr)
        and isinstance(first.value, ast.Constant)
        and isinstance(first.value.value, str)
    ):
        skip.update(range(first.lineno, first.end_lineno + 1))
    start, end = body[0].lineno, node.end_lineno  # type: ignore[attr-defined]
    count = 0
    for number in range(start, end + 1):
        text = source_lines[number - 1].strip()
        if number in skip or not text or text.startswith("#"):
            continue
        count += 1
    return count


def long_functions(limit: int = MAX_FUNCTION_LINES) -> list[str]:
    """``module:function (n lines)`` for every function over ``limit`` lines of code."""
    found = []
    for name, path in _modules().items():
        source = path.read_text(encoding="utf-8")
        lines = source.splitlines()
        for node in ast.walk(ast.parse(source)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = _code_lines(node, lines)
                if n > limit:
                    found.append(f"{name}:{node.name} ({n} lines)")
    return found


def _resolve(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = module.split(".")
    if not is_package:
        base = base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join([*base, node.module] if node.module else base)


def _imports(modules: dict[str, Path]) -> dict[str, list[tuple[str, str | None]]]:
    """Every macif import of every module: (target module, imported name or None)."""
    out: dict[str, list[tuple[str, str | None]]] = {}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        found: list[tuple[str, str | None]] = []
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                found += [(a.name, None) for a in node.names if a.name.startswith("macif")]
            elif isinstance(node, ast.ImportFrom):
                target = _resolve(name, path.name == "__init__.py", node)
                if not target.startswith("macif"):
                    continue
                for alias in node.names:
                    sub = f"{target}.{alias.name}"
                    found.append((sub, None) if sub in modules else (target, alias.name))
        out[name] = found
    return out


def import_cycles() -> list[str]:
    """Import cycles among macif modules (a package's ``__init__`` is left out: a package
    importing its submodules is not a cycle)."""
    modules = _modules()
    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, targets in _imports(modules).items():
        for target, _ in targets:
            if target in modules and target != name:
                graph[name].add(target)
    packages = {n for n, p in modules.items() if p.name == "__init__.py"}
    graph = {n: {t for t in ts if t not in packages} for n, ts in graph.items() if n not in packages}
    cycles: list[str] = []
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycles.append(" -> ".join([*stack[stack.index(nxt):], nxt]))
            elif nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node)
    return cycles


def private_imports() -> list[str]:
    """``module: target.name`` for each private name imported from another macif module."""
    modules = _modules()
    found = []
    for name, targets in _imports(modules).items():
        for target, imported in targets:
            if imported is None or not imported.startswith("_") or imported.startswith("__"):
                continue
            if target.rsplit(".", 1)[-1].endswith("_kernel") and target != name:
                continue  # a kernel's functions, imported by their caller
            found.append(f"{name}: {target}.{imported}")
    # a private module of another package (``macif.io._common`` from ``macif.tiles``); the
    # private modules of ``macif`` itself (``_validation``, ``_typing``, ...) serve every module
    for name, targets in _imports(modules).items():
        own_package = name if modules[name].name == "__init__.py" else name.rpartition(".")[0]
        for target, _ in targets:
            parts = target.split(".")
            for depth, part in enumerate(parts):
                if not part.startswith("_") or part.startswith("__"):
                    continue
                owner = ".".join(parts[:depth])
                is_kernel = part.endswith("_kernel")
                if not (own_package + ".").startswith(owner + ".") and not is_kernel:
                    found.append(f"{name}: private module {target}")
                break
    # attribute access to another module's private name (``module._name``)
    for name, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Attribute)
                and node.attr.startswith("_")
                and not node.attr.startswith("__")
                and isinstance(node.value, ast.Name)
                and node.value.id not in ("self", "cls")
                and node.value.id in _imported_module_names(tree)
            ):
                found.append(f"{name}: {node.value.id}.{node.attr}")
    return sorted(set(found))


def _imported_module_names(tree: ast.Module) -> set[str]:
    names = set()
    for node in ast.walk(tree):
        if (isinstance(node, ast.ImportFrom) and node.level > 0) or (
            isinstance(node, ast.ImportFrom) and (node.module or "").startswith("macif")
        ):
            names.update(a.asname or a.name for a in node.names)
    return names


def _layer(module: str) -> int | None:
    parts = module.split(".")
    return LAYERS.get(parts[1] if len(parts) > 1 else "")


def layer_violations() -> list[str]:
    """Imports of a higher layer (docs/architecture.md), and modules in no layer."""
    modules = _modules()
    found = []
    for name, targets in _imports(modules).items():
        own = _layer(name)
        if own is None:
            found.append(f"{name}: in no layer of LAYERS")
            continue
        for target, _ in targets:
            other = _layer(target)
            if other is not None and other > own:
                found.append(f"{name} (layer {own}) imports {target} (layer {other})")
    return sorted(set(found))


def function_level_imports() -> list[str]:
    """macif imports inside functions outside the CLI (which loads lazily so ``macif --help``
    starts fast): only the numba kernels may be imported there (so ``import macif`` does not
    load numba)."""
    modules = _modules()
    found = []
    for name, path in modules.items():
        if name == "macif" or name.startswith("macif.cli"):
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for func in ast.walk(tree):
            if not isinstance(func, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for node in ast.walk(func):
                if not isinstance(node, ast.ImportFrom):
                    continue
                target = _resolve(name, path.name == "__init__.py", node)
                if not target.startswith("macif"):
                    continue
                names = [a.name for a in node.names]
                if target.endswith("_kernel") or all(n.endswith("_kernel") for n in names):
                    continue
                found.append(f"{name}:{func.name} imports {target} ({', '.join(names)})")
    return sorted(set(found))


def doc_citations() -> list[str]:
    """Citations of documents that do not exist in the repository, or live outside it."""
    found = []
    files = [*PACKAGE.rglob("*.py"), *(ROOT / "tests").glob("*.py"), ROOT / "README.md"]
    for path in files:
        if path.resolve() == Path(__file__).resolve():
            continue
        text = path.read_text(encoding="utf-8")
        rel = path.relative_to(ROOT)
        if path.name == "test_house.py":
            continue
        for match in EXTERNAL_DOCS.finditer(text):
            found.append(f"{rel}: cites {match.group(0)}, which is not in the repository")
        for match in CITED_DOC.finditer(text):
            if not (ROOT / match.group(0)).is_file():
                found.append(f"{rel}: cites {match.group(0)}, which does not exist")
    return found


CHECKS = {
    "long functions": long_functions,
    "import cycles": import_cycles,
    "private imports": private_imports,
    "layers": layer_violations,
    "function-level imports": function_level_imports,
    "doc citations": doc_citations,
}


def main() -> int:
    failed = False
    for title, check in CHECKS.items():
        problems = check()
        print(f"{title}: {len(problems)}")
        for problem in problems:
            print("  " + problem)
        failed |= bool(problems)
    return int(failed)


if __name__ == "__main__":
    sys.exit(main())

"""The package's structure, read from its source: layers without circles, imports at the top, short functions.

docs/architecture.md draws the layers; this test is what keeps the code and the picture the same.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "sb3_dfbt"
#: The benchmark scripts: not layered (they sit above the package), but held to the same function length.
BENCHMARKS = PACKAGE.parent / "benchmarks"
#: The paper matrix's package (``benchmarks/paper_matrix.py`` is its command line), lowest first: a module imports
#: only modules of lower layers. None imports the script (run as ``__main__``, it would be loaded a second time), and
#: ``__init__`` imports none of them: an importer names the module that defines what it uses.
MATRIX = BENCHMARKS / "matrix"
MATRIX_LAYERS: list[tuple[str, ...]] = [
    ("matrix.plan",),
    ("matrix.beliefs",),
    ("matrix.execute", "matrix.tables"),
    ("matrix.study",),
]

#: Lowest first. A module imports only modules of its own layer or a lower one, and never the
#: package root (``sb3_dfbt/__init__.py``, the public face at the very top). The belief wrappers
#: forecast with a belief model, so they sit above ``belief``; the delay wrapper sits below all.
LAYERS: list[tuple[str, ...]] = [
    ("sb3_dfbt.extras", "sb3_dfbt.files", "sb3_dfbt.version", "sb3_dfbt.report"),
    (
        "sb3_dfbt.delays",
        "sb3_dfbt.wrappers",
        "sb3_dfbt.wrappers.delay",
        "sb3_dfbt.wrappers.external",
        "sb3_dfbt.wrappers.flatten",
        "sb3_dfbt.wrappers.registration",
    ),
    ("sb3_dfbt.data",),
    ("sb3_dfbt.belief",),
    ("sb3_dfbt.wrappers.belief", "sb3_dfbt.wrappers.vec_belief"),
    ("sb3_dfbt.common",),
    ("sb3_dfbt.dfbt_sac", "sb3_dfbt.bpql", "sb3_dfbt.adrl"),
    ("sb3_dfbt.evaluation",),
    ("sb3_dfbt.zoo",),
    ("sb3_dfbt.cli", "sb3_dfbt.demo", "sb3_dfbt.__main__"),
]
MAX_FUNCTION_LINES = 60  # body lines after the docstring


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def layer_of(module: str) -> int:
    """The layer of ``module``: that of the longest prefix listed in LAYERS."""
    best, depth = None, -1
    for i, prefixes in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and prefix.count(".") > depth:
                best, depth = i, prefix.count(".")
    if best is None:
        raise AssertionError(f"{module} is in no layer: add it to LAYERS (and to docs/architecture.md)")
    return best


def imported_modules(module: str, node: ast.Import | ast.ImportFrom) -> list[str]:
    """The sb3_dfbt modules an import statement loads (``from pkg import sub`` names the submodule)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names if a.name.split(".")[0] == "sb3_dfbt"]
    if node.level:  # relative
        package = module if MODULES[module].name == "__init__.py" else module.rpartition(".")[0]
        base = package.split(".")[: len(package.split(".")) - node.level + 1]
        target = ".".join(base + ([node.module] if node.module else []))
    else:
        target = node.module or ""
    if target.split(".")[0] != "sb3_dfbt":
        return []
    return [f"{target}.{a.name}" if f"{target}.{a.name}" in MODULES else target for a in node.names]


def module_imports() -> dict[str, list[tuple[str, ast.stmt, bool]]]:
    """module -> [(imported module, statement, at module level)]."""
    out: dict[str, list[tuple[str, ast.stmt, bool]]] = {}
    for module, path in MODULES.items():
        tree = ast.parse(path.read_text())
        top = {id(n) for n in tree.body}
        found = []
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                found += [(t, node, id(node) in top) for t in imported_modules(module, node)]
        out[module] = found
    return out


IMPORTS = module_imports()


def test_every_module_has_a_layer():
    for module in MODULES:
        if module != "sb3_dfbt":
            layer_of(module)


def test_no_module_imports_a_higher_layer_or_the_package_root():
    wrong = []
    for module, imports in IMPORTS.items():
        if module == "sb3_dfbt":  # the root re-exports the public names
            continue
        for target, node, _ in imports:
            if target == "sb3_dfbt":
                wrong.append(f"{module}:{node.lineno} imports the package root")
            elif layer_of(target) > layer_of(module):
                wrong.append(f"{module}:{node.lineno} imports {target}, a higher layer")
    assert not wrong, "\n".join(wrong)


def test_no_import_circles():
    graph = {m: {t for t, _, _ in imps if t in MODULES and not t.startswith(m + ".")} for m, imps in IMPORTS.items()}
    # A package's __init__ importing its own submodules is how packages export; the rest must be a DAG.
    state: dict[str, int] = {}
    cycle: list[str] = []

    def visit(node: str, path: list[str]) -> bool:
        state[node] = 1
        for nxt in graph.get(node, ()):
            if state.get(nxt) == 1:
                cycle.extend(path[path.index(nxt) :] + [node, nxt] if nxt in path else [node, nxt])
                return True
            if state.get(nxt) is None and visit(nxt, path + [node]):
                return True
        state[node] = 2
        return False

    for module in graph:
        if state.get(module) is None and visit(module, []):
            break
    assert not cycle, " -> ".join(cycle)


def test_internal_imports_sit_at_the_top_of_the_module():
    hidden = [
        f"{module}:{node.lineno} imports {target} inside a function"
        for module, imports in IMPORTS.items()
        for target, node, at_top in imports
        if not at_top and module not in ("sb3_dfbt", "sb3_dfbt.wrappers")  # the lazy public names
    ]
    assert not hidden, "\n".join(hidden)


def test_every_lazy_import_says_why():
    """An import inside a function (a third-party one: internal ones are refused above) carries a comment."""
    unexplained = []
    for module, path in MODULES.items():
        lines = path.read_text().splitlines()
        tree = ast.parse(path.read_text())
        for fn in ast.walk(tree):
            if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)) or module in (
                "sb3_dfbt",
                "sb3_dfbt.wrappers",
            ):
                continue
            imports = [n for n in ast.walk(fn) if isinstance(n, (ast.Import, ast.ImportFrom))]
            if not imports:
                continue
            first = min(n.lineno for n in imports)
            context = " ".join(lines[max(0, first - 4) : first + len(imports)])
            if "#" not in context or "lazy" not in context.lower():
                unexplained.append(f"{module}:{first} ({fn.name})")
    assert not unexplained, "imports inside functions need a '# Lazy ...: why' comment: " + ", ".join(unexplained)


def matrix_imports(node: ast.stmt) -> list[str]:
    """The modules of the matrix's package, and its script, that an import statement loads."""
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    elif isinstance(node, ast.ImportFrom) and not node.level:
        names = [node.module or ""]
        if node.module == "matrix":  # from matrix import plan: the submodule
            names = [f"matrix.{a.name}" for a in node.names]
    else:
        names = []
    return [n for n in names if n.split(".")[0] in ("matrix", "paper_matrix")]


def test_the_matrix_package_is_layered_and_never_imports_its_script():
    layer = {m: i for i, modules in enumerate(MATRIX_LAYERS) for m in modules}
    wrong = []
    for path in sorted(MATRIX.glob("*.py")):
        module = "matrix" if path.stem == "__init__" else f"matrix.{path.stem}"
        if module != "matrix" and module not in layer:
            wrong.append(f"{module} is in no layer: add it to MATRIX_LAYERS")
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            for target in matrix_imports(node):
                if module == "matrix" or target.split(".")[0] == "paper_matrix":
                    wrong.append(f"{module}:{node.lineno} imports {target}")
                elif target not in layer or layer[target] >= layer[module]:
                    wrong.append(f"{module}:{node.lineno} imports {target}, not a lower layer")
    assert not wrong, "\n".join(wrong)


#: Every Python file of the package, its tests and its benchmarks: one torch import style for all of them.
TORCH_STYLE_FILES = {
    str(p.relative_to(PACKAGE.parent)): p
    for folder in ("sb3_dfbt", "tests", "benchmarks")
    for p in sorted((PACKAGE.parent / folder).rglob("*.py"))
}
DOCTEST_TORCH_IMPORT = re.compile(r"^[ \t]*>>> import torch(?! as th$)(.*)$", re.M)


def torch_imports_not_as_th(source: str) -> list[str]:
    """The torch imports of ``source`` that are not SB3's ``import torch as th``, doctests included.

    ``import torch`` and ``import torch.nn.functional as F`` are refused; a ``from torch... import`` is allowed, as
    SB3 writes ``from torch import nn`` and ``from torch.nn import functional as F``.
    """
    wrong = [
        f"{node.lineno}: import {a.name}" + (f" as {a.asname}" if a.asname else "")
        for node in ast.walk(ast.parse(source))
        if isinstance(node, ast.Import)
        for a in node.names
        if a.name.split(".")[0] == "torch" and (a.name, a.asname) != ("torch", "th")
    ]
    wrong += [
        f"{source[: m.start()].count(chr(10)) + 1}: {m.group(0).strip()}" for m in DOCTEST_TORCH_IMPORT.finditer(source)
    ]
    return wrong


@pytest.mark.parametrize("module", sorted(TORCH_STYLE_FILES))
def test_torch_is_imported_as_th(module):
    wrong = torch_imports_not_as_th(TORCH_STYLE_FILES[module].read_text())
    assert not wrong, f"{module}: write `import torch as th` (SB3's style): " + ", ".join(wrong)


def _body_lines(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    body = fn.body
    has_doc = (
        isinstance(body[0], ast.Expr)
        and isinstance(body[0].value, ast.Constant)
        and isinstance(body[0].value.value, str)
    )
    first = body[1].lineno if has_doc and len(body) > 1 else body[0].lineno
    return 0 if has_doc and len(body) == 1 else fn.end_lineno - first + 1


SHORT_FUNCTION_FILES = {
    **MODULES,
    **{f"benchmarks/{p.relative_to(BENCHMARKS)}": p for p in sorted(BENCHMARKS.rglob("*.py"))},
}


@pytest.mark.parametrize("module", sorted(SHORT_FUNCTION_FILES))
def test_functions_are_short(module):
    long = [
        f"{fn.name} ({_body_lines(fn)} lines)"
        for fn in ast.walk(ast.parse(SHORT_FUNCTION_FILES[module].read_text()))
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)) and _body_lines(fn) > MAX_FUNCTION_LINES
    ]
    assert not long, f"{module}: split {', '.join(long)} (at most {MAX_FUNCTION_LINES} lines after the docstring)"


def test_the_checker_sees_a_violation():
    """The rules above are not vacuous: a higher-layer import and a long function are caught, benchmarks too."""
    assert "benchmarks/paper_matrix.py" in SHORT_FUNCTION_FILES
    assert {f"benchmarks/matrix/{m.split('.')[1]}.py" for ms in MATRIX_LAYERS for m in ms} <= set(SHORT_FUNCTION_FILES)
    assert matrix_imports(ast.parse("from matrix import plan, tables").body[0]) == ["matrix.plan", "matrix.tables"]
    assert matrix_imports(ast.parse("import paper_matrix").body[0]) == ["paper_matrix"]
    assert layer_of("sb3_dfbt.belief.dfbt") < layer_of("sb3_dfbt.zoo")
    assert imported_modules("sb3_dfbt.belief.base", ast.parse("from sb3_dfbt.zoo import register").body[0]) == [
        "sb3_dfbt.zoo"
    ]
    assert (
        torch_imports_not_as_th("import torch as th\nfrom torch import nn\nfrom torch.nn import functional as F") == []
    )
    assert torch_imports_not_as_th("def f():\n    import torch\n") == ["2: import torch"]
    assert torch_imports_not_as_th("import torch.nn.functional as F") == ["1: import torch.nn.functional as F"]
    assert torch_imports_not_as_th('"""\n>>> import torch\n>>> import torch as th\n"""') == ["2: >>> import torch"]
    long_fn = ast.parse("def f():\n    '''doc'''\n" + "    x = 1\n" * (MAX_FUNCTION_LINES + 1)).body[0]
    assert _body_lines(long_fn) == MAX_FUNCTION_LINES + 1

"""The package's layering: no import cycle anywhere in madri_core, counting the imports inside functions too (a
cycle there is a layering one all the same: two modules that each need the other); and no function longer than
MAX_LINES without the reason written in it."""
import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "madri_core"
MAX_LINES = 60  # a function's lines, its docstring included
REASON = "# long because"  # a comment inside a longer function, saying why it stays whole


def module_names(root: Path) -> dict[str, Path]:
    out = {}
    for f in root.rglob("*.py"):
        parts = f.relative_to(root.parent).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return out


def import_graph(root: Path) -> dict[str, set[str]]:
    """module -> the package's modules it imports (at module level or in a function)."""
    mods = module_names(root)
    graph = {m: set() for m in mods}
    for name, f in mods.items():
        package = name if f.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(f.read_text())):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[:len(package.split(".")) - node.level + 1]
                    base = ".".join(up + ([node.module] if node.module else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]
            graph[name] |= {t for t in targets if t in mods and t != name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycle_in_madri_core():
    graph = import_graph(PACKAGE)
    assert "madri_core.sim.motion" in graph["madri_core.sim.failures"]  # the walk sees relative imports
    assert "madri_core.live.replay" in graph["madri_core.live.enrol"]  # and those inside functions
    found = cycles(graph)
    assert not found, f"import cycles in madri_core: {found}"


def test_the_cycle_check_finds_a_cycle_through_a_function_level_import(tmp_path):
    pkg = tmp_path / "madri_core"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "a.py").write_text("from . import b\n")
    (pkg / "sub" / "b.py").write_text("def f():\n    from .a import g\n")
    (pkg / "c.py").write_text("from .sub.a import x\n")
    assert cycles(import_graph(pkg)) == [["madri_core.sub.a", "madri_core.sub.b"]]


def long_functions(root: Path, max_lines: int = MAX_LINES) -> list[str]:
    """`file:function (lines)` for each function over max_lines lines that does not say why (REASON)."""
    out = []
    for f in sorted(root.rglob("*.py")):
        text = f.read_text()
        lines = text.splitlines()
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                body = "\n".join(lines[node.lineno - 1:node.end_lineno])
                if n > max_lines and REASON not in body:
                    out.append(f"{f.relative_to(root.parent)}:{node.name} ({n} lines)")
    return out


def test_no_function_in_madri_core_is_longer_than_sixty_lines_without_a_reason():
    found = long_functions(PACKAGE)
    assert not found, f"functions over {MAX_LINES} lines with no '{REASON} ...' comment: {found}"


def test_the_length_check_counts_a_long_function_and_accepts_a_stated_reason(tmp_path):
    pkg = tmp_path / "madri_core"
    pkg.mkdir()
    body = "".join(f"    x{i} = {i}\n" for i in range(70))
    (pkg / "a.py").write_text(f"def short():\n    return 1\n\n\ndef long():\n{body}")
    (pkg / "b.py").write_text(f"def kept():\n    {REASON} one table of cases reads best whole\n{body}")
    assert long_functions(pkg) == ["madri_core/a.py:long (71 lines)"]

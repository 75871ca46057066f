"""CONTRIBUTING's house rules on imports, read from the source (no import, no run): no ``_private`` name of ours is
imported or reached across modules in depthbench/, tests/, scripts/ or hydra_plugins/; test modules share helpers
through tests/helpers.py, never through one another; the package imports neither the tests nor the Hydra plugin; no
file edits ``sys.path``; hydra_plugins/depthbench_search holds only the class Hydra must find; config.yaml leaves the
list of each group's options to its folder."""
import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("depthbench", "tests", "scripts", "hydra_plugins", "benchmarks")
OURS = ("depthbench", "tests", "hydra_plugins", "scripts")  # the top-level names whose privates are ours to keep


def private(name: str) -> bool:
    """``_x``; not ``__x__`` (Python's), nor ``_target_`` and its kin (Hydra's config keys)."""
    return name.startswith("_") and not name.endswith("_")


def module_name(path: Path) -> str:
    parts = list(path.with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path, tree: ast.Module):
    """(line, module, name or None, alias or None) of each import in ``path`` (relative ones made absolute)."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name, None, a.asname
        elif isinstance(node, ast.ImportFrom):
            module = node.module or ""
            if node.level:  # from . import x / from ..a import b, relative to the package the file is in
                package = module_name(path).split(".")[: None if path.name == "__init__.py" else -1]
                package = package[: len(package) - node.level + 1]
                module = ".".join([*package, *([module] if module else [])])
            for a in node.names:
                yield node.lineno, module, a.name, a.asname


def root_name(node: ast.expr) -> str | None:
    """``a`` of ``a.b.c``, ``a.b()``, ``a``."""
    while isinstance(node, (ast.Attribute, ast.Call)):
        node = node.value if isinstance(node, ast.Attribute) else node.func
    return node.id if isinstance(node, ast.Name) else None


def private_uses(path: Path, source: str) -> list[str]:
    """Each private name of ours this file takes from another module: imported (``from m import _x``, a private
    module ``m._y``), reached on an imported module or object or one made by it (``m._x``, ``Cls._x``,
    ``x = Cls(); x._y``), or patched by name
    (``setattr(m, "_x", ...)``, ``monkeypatch.setattr("depthbench.m._x", ...)``)."""
    tree, found, bound = ast.parse(source), [], set()
    for line, module, name, asname in imports(path, tree):
        if not module.startswith(OURS):
            continue
        if any(private(p) for p in module.split(".")):
            found.append(f"{path}:{line}: imports the private module {module}")
        if name is not None and private(name):
            found.append(f"{path}:{line}: from {module} import {name}")
        bound.add(asname or (name if name is not None else module.split(".")[0]))
    for node in ast.walk(tree):  # an object made by a class or function of ours: x = Ours(...) / with Ours() as x
        made = [(t, node.value) for t in node.targets] if isinstance(node, ast.Assign) else \
            [(i.optional_vars, i.context_expr) for i in node.items] if isinstance(node, ast.With) else []
        for target, value in made:
            if isinstance(target, ast.Name) and isinstance(value, ast.Call) and root_name(value.func) in bound:
                bound.add(target.id)
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and private(node.attr):
            if root_name(node.value) in bound:
                found.append(f"{path}:{node.lineno}: {ast.unparse(node)}")
        if isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", None)) == "setattr" \
                and len(node.args) > 1:
            target, name = node.args[0], node.args[1]
            on_module = isinstance(target, ast.Name) and target.id in bound and isinstance(name, ast.Constant) \
                and isinstance(name.value, str) and private(name.value)
            by_path = isinstance(target, ast.Constant) and isinstance(target.value, str) \
                and target.value.startswith(OURS) and any(private(p) for p in target.value.split("."))
            if on_module or by_path:
                found.append(f"{path}:{node.lineno}: {ast.unparse(node)}")
    return found


def sources():
    for folder in FOLDERS:
        for path in sorted((ROOT / folder).rglob("*.py")):
            yield path.relative_to(ROOT), path.read_text()


def test_the_checker_finds_each_kind_of_private_use():
    source = ("from depthbench.tracking import _open, run\nfrom depthbench import tracking\nimport depthbench.data._x\n"
              "from . import _sibling\nfrom tests import helpers as h\nfrom hydra._internal import utils\n"
              "tracking._store()\nrun._cache\nh._private\nmonkeypatch.setattr(tracking, '_uri', 1)\n"
              "monkeypatch.setattr('depthbench.tracking._uri', 1)\nself._mine\nutils._get_cls_name\n"
              "cb = tracking.Callback()\ncb._close()\nwith h.Cluster() as c:\n    c._conf\n")
    found = private_uses(Path("tests/test_x.py"), source)
    assert sorted(f.split(": ", 1)[1] for f in found) == sorted([
        "from depthbench.tracking import _open", "imports the private module depthbench.data._x",
        "from tests import _sibling", "tracking._store", "run._cache", "h._private",
        "monkeypatch.setattr(tracking, '_uri', 1)", "monkeypatch.setattr('depthbench.tracking._uri', 1)", "cb._close",
        "c._conf"]), found
    # a module's own privates, and third-party ones (docs/dependencies.md lists those), are not its business
    assert private_uses(Path("depthbench/x.py"), "_a = 1\nprint(_a)\nimport hydra\nhydra._internal\n") == []


def test_no_private_name_is_used_across_modules():
    found = [f for path, source in sources() for f in private_uses(path, source)]
    assert not found, ("make these public (and list them in the module's __all__) or keep them inside:\n"
                       + "\n".join(found))


def test_test_modules_share_helpers_through_tests_helpers_only():
    """A test module's helpers break when that test is tidied: what two modules share lives in tests/helpers.py (or a
    fixture in conftest.py, or a support module such as tests/servers.py), never in a test_*.py another imports."""
    found = [f"{path}:{line}: {module}" for path, source in sources() for line, module, name, _ in imports(path,
             ast.parse(source)) if module.startswith("tests.test_")
             or (module == "tests" and str(name).startswith("test_"))]
    assert not found, "move what these import into tests/helpers.py:\n" + "\n".join(found)


@pytest.mark.parametrize("forbidden", ["tests", "hydra_plugins", "scripts"])
def test_the_package_imports_neither_tests_nor_scripts_nor_the_plugin(forbidden):
    """The wheel ships depthbench/ without tests/; Hydra finds the plugin, the package never imports it (the search is
    depthbench/search/)."""
    found = [f"{path}:{line}: {module}" for path, source in sources() if path.parts[0] == "depthbench"
             for line, module, _, _ in imports(path, ast.parse(source)) if module.split(".")[0] == forbidden]
    assert not found, "\n".join(found)


def test_no_file_edits_sys_path():
    """Scripts that use the tests' helpers run from the repo root as ``python -m scripts.<name>``."""
    found = [f"{path}:{node.lineno}: {ast.unparse(node)}" for path, source in sources()
             for node in ast.walk(ast.parse(source)) if isinstance(node, ast.Attribute)
             and node.attr in ("insert", "append", "extend") and ast.unparse(node.value) == "sys.path"]
    assert not found, "\n".join(found)


def test_the_search_plugin_is_one_thin_class():
    """Hydra instantiates sweepers only from ``hydra_plugins``: that class is all the search keeps there."""
    modules = sorted((ROOT / "hydra_plugins" / "depthbench_search").glob("*.py"))
    defined = [(m.name, type(node).__name__, node.name) for m in modules for node in ast.parse(m.read_text()).body
               if isinstance(node, (ast.FunctionDef, ast.ClassDef, ast.AsyncFunctionDef))]
    assert defined == [("search_sweeper.py", "ClassDef", "SearchSweeper")], defined


def test_config_yaml_lists_no_group_options_by_hand():
    """A new option is its files alone: config.yaml's defaults comments say what each default is and leave the list of
    options to the group folders, which ``--help`` shows (tests/test_config.py checks it lists every one)."""
    lines = (ROOT / "conf" / "config.yaml").read_text().split("defaults:\n", 1)[1].split("\n\n", 1)[0]
    listed = [line for line in lines.splitlines() if re.search(r"#.*\S \| \S", line)]
    assert not listed, "drop these option lists (python -m depthbench --help lists the options):\n" + "\n".join(listed)


def test_every_mlflow_call_lives_in_the_tracking_package():
    """No module of depthbench/ outside depthbench/tracking/ (nor the plugin) imports ``mlflow``; a script may only
    where it measures MLflow itself, and its docstring says so."""
    found = []
    for path, source in sources():
        tree = ast.parse(source)
        lines = [line for line, module, _, _ in imports(path, tree) if module.split(".")[0] == "mlflow"]
        if not lines or path.parts[0] == "tests" or path.parts[:2] == ("depthbench", "tracking"):
            continue
        if path.parts[0] == "scripts" and "measures MLflow itself" in " ".join((ast.get_docstring(tree) or "").split()):
            continue
        found += [f"{path}:{line}" for line in lines]
    assert not found, "go through depthbench.tracking (a script measuring MLflow says so in its docstring):\n" + \
        "\n".join(found)


def import_graph(folder: str = "depthbench") -> dict[str, set[str]]:
    """Module → the modules of ``folder`` it imports, at its top or inside a function (an import made late to save
    time still ties the two); ``if TYPE_CHECKING:`` imports are left out, since they never run."""
    files = {module_name(p.relative_to(ROOT)): p for p in sorted((ROOT / folder).rglob("*.py"))}
    graph = {}
    for name, path in files.items():
        tree = ast.parse(path.read_text())
        skip = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If)
                and "TYPE_CHECKING" in ast.unparse(node.test)
                for b in node.body for n in ast.walk(b)}
        edges = set()
        for node in ast.walk(tree):
            if id(node) in skip or not isinstance(node, (ast.Import, ast.ImportFrom)):
                continue
            for _, module, imported, _ in imports(path.relative_to(ROOT), ast.Module(body=[node], type_ignores=[])):
                target = f"{module}.{imported}" if f"{module}.{imported}" in files else module
                if target in files and target != name:
                    edges.add(target)
        graph[name] = edges
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected groups of more than one module (Tarjan's algorithm), each sorted."""
    index, low, stack, on, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v), on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                found.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_circle_finder_finds_a_circle_through_a_late_import():
    assert circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert circles({"a": {"b"}, "b": set()}) == []


@pytest.mark.parametrize("folder", ["depthbench", "benchmarks"])
def test_no_import_circle_between_modules(folder):
    """A circle ties every module on it to every other: none may be changed, tested or read alone. Break one by moving
    what two modules share into a third that imports neither (as ``depthbench.console`` holds the bar and the clock
    that the training loop and the sweep's progress both print)."""
    found = circles(import_graph(folder))
    assert not found, "import circles (module → module it imports):\n" + "\n".join(
        " ↔ ".join(group) for group in found)


def test_no_code_line_is_longer_than_120_characters():
    """A reader's window and a side-by-side diff hold 120 characters; a longer line wraps or hides its end."""
    found = [f"{path}:{n}: {len(line)}" for path, source in sources() if path.parts[0] in ("depthbench", "tests",
             "scripts", "benchmarks") for n, line in enumerate(source.splitlines(), 1)
             if len(line) > 120]
    assert not found, "wrap these lines (at most 120 characters):\n" + "\n".join(found)

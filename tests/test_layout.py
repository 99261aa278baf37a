"""The package layout: no import cycles between the project's modules, no imports hidden in
functions to get around one, and one registry entry per trained method."""

import ast
from pathlib import Path

import pytest

from dcjax.networks import QModel, zero_params
from envs_jax.fisheries import multi_boat
from experiments import crosswalk_methods as cm
from experiments import fisheries_methods as fm

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("dcjax", "envs_jax", "experiments", "benchmarks")


def _module(path: Path) -> str:
    return ".".join(path.relative_to(ROOT).with_suffix("").parts)


def _imports(tree: ast.Module, known: set[str], module: str) -> tuple[set[str], list[int]]:
    """The project modules ``tree`` imports at its top level, and the lines of any project
    import inside a function or class."""
    top, nested = set(), []

    def targets(node) -> set[str]:
        found = set()
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the module's own package
                package = module.rsplit(".", node.level)[0]
                base = f"{package}.{base}" if base else package
            names = [base, *(f"{base}.{a.name}" for a in node.names)]
        else:
            return found
        return {n for n in names if n in known}

    for node in tree.body:
        top |= targets(node)
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            for inner in ast.walk(node):
                if targets(inner):
                    nested.append(inner.lineno)
    return top, nested


def _graph() -> tuple[dict[str, set[str]], dict[str, list[int]]]:
    paths = [p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")]
    known = {_module(p).removesuffix(".__init__") for p in paths}
    graph, nested = {}, {}
    for path in paths:
        name = _module(path).removesuffix(".__init__")
        graph[name], lines = _imports(ast.parse(path.read_text()), known, name)
        graph[name].discard(name)
        if lines:
            nested[name] = lines
    return graph, nested


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}  # 1 on the path, 2 done
    path: list[str] = []

    def visit(node) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt) :] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_the_modules_import_each_other_without_a_cycle():
    graph, _ = _graph()
    assert "experiments.fisheries_f1" in graph["experiments.fisheries"]  # the graph is read
    assert _cycle(graph) is None, " -> ".join(_cycle(graph))


def test_the_cycle_check_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None


def test_no_project_import_is_hidden_in_a_function():
    _, nested = _graph()
    assert nested == {}


@pytest.mark.slow
@pytest.mark.parametrize("env", ["crosswalk", "fisheries"])
def test_every_registered_method_builds_a_q_model(env):
    if env == "crosswalk":
        blank = zero_params(cm.single_model()[0])
        for name in cm.BUILDERS:
            lo = blank if name in cm.CORRECTIONS else None
            if name == "controller_correction":
                lo = zero_params(cm.model("controller_qpi")[0])
            qmodel, network = cm.model(name, lo)
            assert isinstance(qmodel, QModel) and network["method"] == name
        with pytest.raises(ValueError, match="unknown method 'nope'"):
            cm.model("nope")
        with pytest.raises(ValueError, match="needs the frozen"):
            cm.model("maxsum_correction")
    else:
        for time_aware in (False, True):
            build = fm.Build(multi_boat(time_aware=time_aware), dp_grid=50)
            for name in fm.BUILDERS:
                assert isinstance(fm.q_model(name, build), QModel)
        with pytest.raises(ValueError, match="unknown fisheries method 'nope'"):
            fm.q_model("nope", build)

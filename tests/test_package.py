"""The package as a whole: its import graph has no cycle, no module is over 600 lines, and
nothing in it names a folder outside the repository."""

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "jpg"


def _module(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _runtime_nodes(tree):
    """Every node of ``tree`` but those under ``if TYPE_CHECKING:`` (imports for annotations
    only, never run)."""
    todo = [tree]
    while todo:
        node = todo.pop()
        yield node
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and getattr(child.test, "id", None) == "TYPE_CHECKING":
                todo.extend(child.orelse)
                continue
            todo.append(child)


def import_graph() -> dict[str, set[str]]:
    """``{module: the jpg modules it imports}``, imports inside functions included. The
    package's own ``__init__`` is left out: every submodule's import runs it, and its
    ``__getattr__`` only names what it loads on first use."""
    modules = {_module(p): p for p in PACKAGE.rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        if name == "jpg":
            continue
        deps = set()
        for node in _runtime_nodes(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [f"{node.module}.{a.name}" for a in node.names] + [node.module]
            else:
                continue
            for t in targets:
                while t and t not in modules:  # `from jpg.x import name`: the module jpg.x
                    t = t.rpartition(".")[0]
                if t and t != "jpg" and t != name:
                    deps.add(t)
        graph[name] = deps
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state, stack = {}, []

    def visit(n):
        state[n] = 1
        stack.append(n)
        for d in sorted(graph.get(n, ())):
            if state.get(d) == 1:
                return stack[stack.index(d) :] + [d]
            if d not in state and (c := visit(d)):
                return c
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state and (c := visit(n)):
            return c
    return None


def test_the_cycle_finder_finds_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None


def test_no_import_cycle_in_jpg():
    graph = import_graph()
    assert graph["jpg.eval.protocol"] >= {"jpg.recipe", "jpg.eval.episodes"}  # the graph sees imports
    assert "jpg.data" in graph["jpg.scoring"]
    assert find_cycle(graph) is None, " -> ".join(find_cycle(graph))


@pytest.mark.parametrize("path", sorted(PACKAGE.rglob("*.py")), ids=lambda p: str(p.relative_to(ROOT)))
def test_no_module_over_600_lines(path):
    assert len(path.read_text().splitlines()) <= 600


def test_nothing_in_jpg_names_a_folder_outside_the_repository():
    """`parents[2]` of a module in jpg/ is the checkout's parent (bench.py reached ../shared/ref
    that way); a string in the code (not a docstring) starting "../" or naming "shared/" names
    what a user does not have."""
    for path in PACKAGE.rglob("*.py"):
        text = path.read_text()
        depth = len(path.relative_to(ROOT).parts) - 1  # parents[depth] is the checkout
        for m in re.finditer(r"parents\[(\d+)\]", text):
            assert int(m.group(1)) <= depth, f"{path}: parents[{m.group(1)}] leaves the repository"
        tree = ast.parse(text)
        docs = {id(n.value) for n in ast.walk(tree) if isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant)}
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs:
                v = node.value
                assert not (v.startswith("../") or "shared/" in v), f"{path}: {v!r} names a folder outside the repo"


# Modules whose tests live in another module's file, and why; every other module of jpg/ has
# its own tests/<folder>/test_<module>.py.
TESTED_ELSEWHERE = {
    "jpg/evaluate.py": "tests/eval/test_cli.py",  # `python -m jpg.evaluate`, three lines over jpg.eval.cli
    "jpg/pendulum.py": None,  # SAC's validation on Pendulum-v1: a command run by hand, minutes long (docs/policy.md)
}


def test_the_tests_mirror_the_modules():
    """One test file per module, named after it (a package's own files, jpg/bench/ and
    jpg/weights/, share the package's: tests/test_bench.py, tests/test_weights.py)."""
    missing = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        if path.stem in ("__init__", "__main__") and path.parent == PACKAGE:
            continue
        if rel in TESTED_ELSEWHERE:
            assert TESTED_ELSEWHERE[rel] is None or (ROOT / TESTED_ELSEWHERE[rel]).is_file(), rel
            continue
        folder = path.parent.relative_to(PACKAGE)
        if folder.parts and folder.parts[0] in ("bench", "weights"):
            test = ROOT / "tests" / f"test_{folder.parts[0]}.py"
        elif path.stem == "__init__":
            continue  # a subpackage's __init__ re-exports; its modules have their files
        else:
            test = ROOT / "tests" / folder / f"test_{path.stem}.py"
        if not test.is_file():
            missing.append(f"{rel} -> {test.relative_to(ROOT)}")
    assert missing == []


def test_the_project_speaks_of_the_project():
    """No absolute path outside the repository in what a user reads (README, docs/, train/,
    jpg/), and no issue number or commit-dated bug history in jpg/'s messages and comments:
    those belong in commit messages and tests."""
    outside = re.compile(r"(^|[^A-Za-z0-9_.~])/(work|root|home|Users|mnt)/")
    issue = re.compile(r"\bissues? [0-9]+\b|\(#[0-9]+\)", re.IGNORECASE)
    history = re.compile(r"\b(on|before|since|until) [0-9a-f]{7}\b")
    found = []
    files = [ROOT / "README.md", *(ROOT / "docs").rglob("*"), *(ROOT / "train").rglob("*"), *PACKAGE.rglob("*")]
    for path in files:
        if not path.is_file() or path.suffix not in (".md", ".toml", ".py", ".json", ".txt"):
            continue
        text = path.read_text(errors="replace")
        rel = path.relative_to(ROOT).as_posix()
        for i, line in enumerate(text.splitlines(), 1):
            if outside.search(line):
                found.append(f"{rel}:{i}: an absolute path outside the repository")
            if (rel.startswith(("jpg/", "train/"))) and issue.search(line):
                found.append(f"{rel}:{i}: an issue number")
            if rel.startswith("jpg/") and history.search(line):
                found.append(f"{rel}:{i}: bug history by commit")
    assert not found, "\n".join(found)

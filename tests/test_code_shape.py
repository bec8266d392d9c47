"""Code-shape limits of the package: no function over 80 lines or 8 parameters, and the trainer's
class small enough that Algorithm 1 reads in one sitting (what is not Algorithm 1 lives apart)."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAX_FUNCTION_LINES = 80
MAX_PARAMETERS = 8  # not counting self/cls; *args and **kwargs count one each
MAX_TRAINER_LINES = 300


def _modules():
    for path in sorted((ROOT / "kshot_paper").glob("*.py")):
        yield path, ast.parse(path.read_text(), filename=str(path))


def _lines(node: ast.AST) -> int:
    """From the ``def``/``class`` line to the last line, inclusive."""
    return node.end_lineno - node.lineno + 1


def _parameters(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    a = fn.args
    named = [*a.posonlyargs, *a.args, *a.kwonlyargs]
    if named and named[0].arg in ("self", "cls"):
        named = named[1:]
    return len(named) + (a.vararg is not None) + (a.kwarg is not None)


def _functions(tree: ast.Module):
    """Every function and method, nested ones included, with its qualified name."""
    def walk(node, prefix):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
                name = f"{prefix}{child.name}"
                if not isinstance(child, ast.ClassDef):
                    yield name, child
                yield from walk(child, name + ".")
            else:
                yield from walk(child, prefix)
    yield from walk(tree, "")


def test_the_shape_counters_count_what_the_limits_say():
    tree = ast.parse("class A:\n    def f(self, a, *b, c, **d):\n        pass\n\n"
                     "def g(x, /, y):\n    def h():\n        return 1\n    return h\n")
    found = {name: (_lines(fn), _parameters(fn)) for name, fn in _functions(tree)}
    assert found == {"A.f": (2, 4), "g": (4, 2), "g.h": (2, 0)}


def test_no_function_is_over_80_lines_or_8_parameters():
    over = [f"kshot_paper/{path.name}: {name} has {_lines(fn)} lines, {_parameters(fn)} "
            "parameters"
            for path, tree in _modules() for name, fn in _functions(tree)
            if _lines(fn) > MAX_FUNCTION_LINES or _parameters(fn) > MAX_PARAMETERS]
    assert not over, (f"over {MAX_FUNCTION_LINES} lines or {MAX_PARAMETERS} parameters:\n  "
                      + "\n  ".join(over))


def test_the_trainer_class_is_at_most_300_lines():
    classes = [(path, node) for path, tree in _modules() for node in ast.walk(tree)
               if isinstance(node, ast.ClassDef) and node.name == "KShotTrainer"]
    assert len(classes) == 1, [f"{p.name}:{n.lineno}" for p, n in classes]
    path, node = classes[0]
    assert _lines(node) <= MAX_TRAINER_LINES, (
        f"kshot_paper/{path.name}: class KShotTrainer has {_lines(node)} lines "
        f"(at most {MAX_TRAINER_LINES})")

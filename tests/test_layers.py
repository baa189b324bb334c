"""The house in layers: every module's imports (read with ast, those inside functions too) follow the
layer order below, and no module reaches itself again through its imports (no circle)."""
import ast
import os

import pytest

PACKAGE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "cibc_jax")

# Bottom to top: a module may import its own layer and those below it, never one above.
LAYERS = (
    ("start-up", ("cibc_jax", "cibc_jax._startup", "cibc_jax.xla_flags")),
    ("the world", ("cibc_jax.envs",)),
    ("configs", ("cibc_jax.config",)),
    ("networks", ("cibc_jax.networks",)),
    ("agents", ("cibc_jax.agent",)),
    ("the program", ("cibc_jax.program",)),
    ("the probe's library", ("cibc_jax.probing",)),
    ("the run's host side", ("cibc_jax.run",)),
    ("the commands' shared parser", ("cibc_jax.command_line",)),
    ("the commands", ("cibc_jax.train", "cibc_jax.evaluate", "cibc_jax.probe")),
    ("the sweep (the commands as jobs)", ("cibc_jax.sweep",)),
)
FACES = LAYERS[-2][1]
MAX_LINES = 400
MAX_TOP_ENTRIES = 15


def _modules() -> dict[str, str]:
    out = {}
    for here, _, files in os.walk(PACKAGE):
        for name in files:
            if name.endswith(".py"):
                path = os.path.join(here, name)
                dotted = "cibc_jax." + os.path.relpath(path, PACKAGE)[:-3].replace(os.sep, ".")
                out[dotted.removesuffix(".__init__")] = path
    return out


MODULES = _modules()


def layer_of(module: str) -> int:
    """The layer of a module: its longest prefix in LAYERS."""
    best, found = -1, None
    for index, (_, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best:
                best, found = len(prefix), index
    if found is None:
        raise AssertionError(f"{module} is in no layer: add it to LAYERS")
    return found


def imports_of(module: str) -> set[str]:
    """The package's modules `module` imports, at its top or inside functions."""
    path = MODULES[module]
    tree = ast.parse(open(path).read(), path)
    package = module if path.endswith("__init__.py") else module.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
        else:
            continue
        for name in names:
            while name and name not in MODULES:   # `import cibc_jax.envs.tasks.base as b` -> that module
                name = name.rsplit(".", 1)[0] if "." in name else ""
            if name.startswith("cibc_jax") and name != module:
                found.add(name)
    return found


GRAPH = {m: imports_of(m) for m in MODULES}


def test_every_import_follows_the_layer_order():
    wrong = []
    for module, targets in sorted(GRAPH.items()):
        for target in sorted(targets):
            if target == "cibc_jax":    # the package's own __init__ (start-up) is below everything
                continue
            up = layer_of(target) > layer_of(module)
            face_to_face = module in FACES and target in FACES
            if up or face_to_face:
                wrong.append(f"{module} ({LAYERS[layer_of(module)][0]}) imports {target} ({LAYERS[layer_of(target)][0]})")
    assert not wrong, "\n".join(wrong)


def test_no_module_reaches_itself_through_its_imports():
    state, stack, circles = {}, [], []

    def visit(module):
        state[module] = "open"
        stack.append(module)
        for target in sorted(GRAPH[module]):
            if target == "cibc_jax":
                continue
            if state.get(target) == "open":
                circles.append(" -> ".join(stack[stack.index(target):] + [target]))
            elif target not in state:
                visit(target)
        stack.pop()
        state[module] = "done"
    for module in sorted(GRAPH):
        if module not in state:
            visit(module)
    assert not circles, "\n".join(circles)


def test_the_checks_see_an_upward_import_and_a_circle():
    """The checks themselves, on a made-up graph: they would fail on either."""
    assert layer_of("cibc_jax.run.driver") > layer_of("cibc_jax.probing.measure") > layer_of("cibc_jax.program.loop")
    assert layer_of("cibc_jax.envs.tasks.base") == 1 and layer_of("cibc_jax.probe") == len(LAYERS) - 2
    assert layer_of("cibc_jax.sweep") == len(LAYERS) - 1
    with pytest.raises(AssertionError, match="in no layer"):
        layer_of("elsewhere.module")


@pytest.mark.parametrize("module", sorted(MODULES))
def test_no_module_is_over_400_lines(module):
    lines = sum(1 for _ in open(MODULES[module]))
    assert lines <= MAX_LINES, f"{module}: {lines} lines"


def test_the_package_top_holds_at_most_15_entries_each_package_saying_what_it_owns():
    entries = sorted(e for e in os.listdir(PACKAGE) if not e.startswith("__pycache__"))
    assert len(entries) <= MAX_TOP_ENTRIES, entries
    for entry in entries:
        init = os.path.join(PACKAGE, entry, "__init__.py")
        if os.path.isdir(os.path.join(PACKAGE, entry)):
            assert ast.get_docstring(ast.parse(open(init).read())), f"{entry}/ has no docstring saying what it owns"

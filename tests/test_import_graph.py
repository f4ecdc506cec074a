"""The package's import graph, read with ``ast``: no cycles, and the stages layered.

Every ``import`` counts, at module level or inside a function: an import kept
inside a function still makes the two modules depend on each other.
"""

import ast
import pathlib

import asmc_jax

PACKAGE = pathlib.Path(asmc_jax.__file__).parent

# Stage packages, lowest first: a module may import its own stage and those
# below it, never one above (the CLI sits on top and nothing imports it).
LAYERS = ("model", "dynamics", "control", "io", "plants", "engines", "spec",
          "sweep", "tuning", "studies", "viz", "cli")
# Shared modules every stage may use (they import only ``model`` and each other).
SHARED = ("asmc_jax.checks", "asmc_jax.validation", "asmc_jax.runtime")


def _modules() -> dict[str, pathlib.Path]:
  modules = {}
  for path in PACKAGE.rglob("*.py"):
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
      parts = parts[:-1]
    modules[".".join(parts)] = path
  return modules


def _imports(name: str, path: pathlib.Path, modules) -> set[str]:
  """The package's modules that ``name`` imports (submodules named by ``from p import m``)."""
  is_package = path.name == "__init__.py"
  found = set()
  for node in ast.walk(ast.parse(path.read_text())):
    if isinstance(node, ast.Import):
      found.update(a.name for a in node.names if a.name in modules)
    elif isinstance(node, ast.ImportFrom):
      if node.level:
        base = name.split(".") if is_package else name.split(".")[:-1]
        base = base[:len(base) - node.level + 1]
        source = ".".join(base + ([node.module] if node.module else []))
      else:
        source = node.module or ""
      for alias in node.names:
        if f"{source}.{alias.name}" in modules:
          found.add(f"{source}.{alias.name}")
        elif source in modules:
          found.add(source)
  found.discard(name)
  return found


def _graph() -> dict[str, set[str]]:
  modules = _modules()
  return {name: _imports(name, path, modules) for name, path in modules.items()}


def _cycles(graph) -> list[list[str]]:
  state, cycles = {}, []

  def visit(node, stack):
    state[node] = "open"
    stack.append(node)
    for child in sorted(graph.get(node, ())):
      if state.get(child) == "open":
        cycles.append(stack[stack.index(child):] + [child])
      elif child not in state:
        visit(child, stack)
    stack.pop()
    state[node] = "done"

  for node in sorted(graph):
    if node not in state:
      visit(node, [])
  return cycles


def _stage(module: str):
  parts = module.split(".")
  return parts[1] if len(parts) > 1 and parts[1] in LAYERS else None


def test_the_package_has_no_import_cycle():
  assert _cycles(_graph()) == []


def test_the_cycle_finder_finds_a_cycle():
  assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c", "a"]]
  assert _cycles({"a": {"b"}, "b": set()}) == []


def test_the_graph_sees_imports_inside_functions():
  graph = _graph()
  # ``plants`` imports its MJX plant inside a function (MuJoCo is optional).
  assert "asmc_jax.plants.mjx" in graph["asmc_jax.plants"]
  assert "asmc_jax.tuning.cma_es" in graph["asmc_jax.tuning.loop"]


def test_no_stage_imports_a_stage_above_it():
  upward = []
  for module, imports in _graph().items():
    stage = _stage(module)
    for imported in imports:
      if imported in SHARED or _stage(imported) is None or stage is None:
        continue
      if LAYERS.index(_stage(imported)) > LAYERS.index(stage):
        upward.append(f"{module} -> {imported}")
  assert upward == []


def test_shared_modules_import_only_the_model():
  graph = _graph()
  for module in SHARED:
    assert {_stage(m) for m in graph[module] if m not in SHARED} <= {"model"}, graph[module]


def test_nothing_below_the_cli_imports_it():
  importers = [m for m, imports in _graph().items()
               if _stage(m) != "cli" and any(_stage(i) == "cli" for i in imports)]
  assert importers == []

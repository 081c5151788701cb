"""The package's shape: no import cycles among srh_jax's modules, no module named like a
standard-library module, a small top level, tests/ and benchmarks/ apart, and importing any
submodule leaves `srh_jax.SRHNet` and `srh_jax.predict` what they are."""

import ast
import importlib
import pathlib
import subprocess
import sys

import pytest

import srh_jax

PACKAGE = pathlib.Path(srh_jax.__file__).parent
ROOT = PACKAGE.parent
# Modules directly under srh_jax/ besides its subpackages (__init__ included): the public face
# and a few modules; everything else sits in a subpackage named after its job.
MAX_TOP_LEVEL_MODULES = 8


def _modules():
  """{dotted name: path} of every module of srh_jax."""
  modules = {}
  for path in sorted(PACKAGE.rglob("*.py")):
    parts = path.relative_to(ROOT).with_suffix("").parts
    modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
  return modules


def _imports(path, modules):
  """The srh_jax modules a file imports, at any depth of its code (function bodies too)."""
  found = set()
  for node in ast.walk(ast.parse(path.read_text())):
    if isinstance(node, ast.Import):
      names = [alias.name for alias in node.names]
    elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
      # `from srh_jax import x` imports srh_jax.x where x is a module.
      names = [node.module] + [f"{node.module}.{alias.name}" for alias in node.names]
    else:
      continue
    found.update(name for name in names if name in modules)
  return found


def _cycles(graph):
  """Every strongly connected component of more than one module (or a module importing
  itself), by Tarjan's algorithm."""
  index, low, stack, on_stack, components = {}, {}, [], set(), []

  def visit(node):
    index[node] = low[node] = len(index)
    stack.append(node)
    on_stack.add(node)
    for succ in graph[node]:
      if succ not in index:
        visit(succ)
        low[node] = min(low[node], low[succ])
      elif succ in on_stack:
        low[node] = min(low[node], index[succ])
    if low[node] == index[node]:
      component = set()
      while True:
        member = stack.pop()
        on_stack.discard(member)
        component.add(member)
        if member == node:
          break
      if len(component) > 1 or node in graph[node]:
        components.append(sorted(component))

  for node in graph:
    if node not in index:
      visit(node)
  return components


def test_cycle_finder_finds_a_cycle_through_a_third_module():
  graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": {"e"}}
  assert sorted(_cycles(graph)) == [["a", "b", "c"], ["e"]]
  assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycles():
  modules = _modules()
  # A package's __init__ is imported with each of its submodules: not an edge of the cycle.
  graph = {name: {m for m in _imports(path, modules) if not name.startswith(m + ".")}
           for name, path in modules.items()}
  assert _cycles(graph) == []


def test_no_module_is_named_like_a_standard_library_module():
  # `import io` inside srh_jax/data/ would otherwise be a question of sys.path order.
  clashes = {name for name in _modules() if name.rsplit(".", 1)[-1] in sys.stdlib_module_names}
  assert clashes == set()


def test_the_top_level_holds_a_few_modules():
  top = sorted(path.name for path in PACKAGE.glob("*.py"))
  assert len(top) <= MAX_TOP_LEVEL_MODULES, top


def _top_level_imports(path):
  """The first component of every module a file imports, at any depth of its code."""
  found = set()
  for node in ast.walk(ast.parse(path.read_text())):
    if isinstance(node, ast.Import):
      found.update(alias.name.split(".")[0] for alias in node.names)
    elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
      found.add(node.module.split(".")[0])
  return found


@pytest.mark.parametrize("folder, other", [
    ("tests", "benchmarks"), ("benchmarks", "tests"),
    ("srh_jax", "studies"), ("tests", "studies"), ("benchmarks", "studies")])
def test_tests_and_benchmarks_do_not_import_each_other_nor_the_studies(folder, other):
  importers = sorted(str(path.relative_to(ROOT)) for path in (ROOT / folder).rglob("*.py")
                     if other in _top_level_imports(path))
  assert importers == []


def test_submodules_do_not_shadow_the_package_s_names():
  # In a fresh process: whatever this test process imported already does not matter.
  script = (
      "import importlib, srh_jax\n"
      "from srh_jax import inference\n"
      "from srh_jax.models import srhnet\n"
      f"for name in {sorted(_modules())!r}:\n"
      "  importlib.import_module(name)\n"
      "assert srh_jax.predict is inference.predict, srh_jax.predict\n"
      "assert srh_jax.SRHNet is srhnet.SRHNet, srh_jax.SRHNet\n"
      "print('OK')\n")
  result = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)
  assert result.returncode == 0 and result.stdout.strip() == "OK", result.stderr[-2000:]

"""The package's shape: no import cycles among srh_jax's modules, none over 350 lines, and
importing any submodule leaves `srh_jax.SRHNet` and `srh_jax.predict` what they are."""

import ast
import importlib
import pathlib
import subprocess
import sys

import srh_jax

PACKAGE = pathlib.Path(srh_jax.__file__).parent
ROOT = PACKAGE.parent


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


def test_no_module_over_350_lines():
  long = {name: n for name, path in _modules().items()
          if (n := len(path.read_text().splitlines())) > 350}
  assert long == {}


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

"""The house's import directions (README "Architecture"), checked on the source: every `import` and
`from ... import` statement, at module level or inside a function, is an edge.

    foundations (geometry, grids, params, checkpoint, chat, weights.mapping)
      <- data <- model <- vlm (beside the model, using its layers) <- weights (the name tables)
      <- losses / optim / sharding <- train, posttrain, precompute, the stand-ins
      <- inference <- predict, evaluate, closed_loop, rank;   convert/ above all of ipjax.
"""

from __future__ import annotations

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

# (importer prefix, forbidden imported prefixes, why)
FORBIDDEN = [
    ("ipjax", ("convert",), "convert/ sits above ipjax: it imports ipjax, never the reverse"),
    ("ipjax.geometry", ("ipjax.data", "ipjax.model", "ipjax.vlm", "ipjax.train", "ipjax.inference"),
     "foundations import no package"),
    ("ipjax.grids", ("ipjax.data", "ipjax.model", "ipjax.vlm", "ipjax.train", "ipjax.inference"),
     "foundations import no package"),
    ("ipjax.chat", ("ipjax.data", "ipjax.model", "ipjax.vlm", "ipjax.rank"), "foundations import no package"),
    ("ipjax.data", ("ipjax.model", "ipjax.vlm", "ipjax.weights", "ipjax.losses", "ipjax.train", "ipjax.posttrain",
                    "ipjax.precompute", "ipjax.inference", "ipjax.predict", "ipjax.evaluate", "ipjax.metrics",
                    "ipjax.recover_cameras"),
     "data is the bottom package: what needs a model (the VLM's inputs in the loop, camera recovery) is "
     "passed in by the caller"),
    ("ipjax.model", ("ipjax.vlm", "ipjax.data", "ipjax.losses", "ipjax.train", "ipjax.posttrain", "ipjax.inference",
                     "ipjax.precompute", "ipjax.evaluate"),
     "the model takes arrays: it imports no data, VLM, loss or training code"),
    ("ipjax.vlm", ("ipjax.train", "ipjax.posttrain", "ipjax.precompute", "ipjax.inference", "ipjax.predict",
                   "ipjax.evaluate"),
     "the VLM sits beside the model, below training and inference"),
    ("ipjax.losses", ("ipjax.model", "ipjax.data", "ipjax.vlm", "ipjax.train", "ipjax.inference"),
     "the losses are maths on arrays"),
    ("ipjax.inference", ("ipjax.train", "ipjax.posttrain", "ipjax.evaluate"), "inference does not depend on training"),
    ("ipjax.train", ("ipjax.inference", "ipjax.predict", "ipjax.evaluate"), "training does not depend on inference"),
]


def _module_name(path: pathlib.Path) -> str:
  parts = list(path.relative_to(ROOT).with_suffix("").parts)
  if parts[-1] == "__init__":
    parts = parts[:-1]
  return ".".join(parts)


def _imports(path: pathlib.Path) -> set[str]:
  """Every module `path` imports, absolute (relative imports resolved), at any nesting."""
  mod = _module_name(path)
  package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
  out = set()
  for node in ast.walk(ast.parse(path.read_text(), str(path))):
    if isinstance(node, ast.Import):
      out.update(a.name for a in node.names)
    elif isinstance(node, ast.ImportFrom):
      if node.level:
        base = package.split(".")[: len(package.split(".")) - node.level + 1]
        name = ".".join(base + ([node.module] if node.module else []))
      else:
        name = node.module or ""
      out.add(name)
      out.update(f"{name}.{a.name}" for a in node.names)  # `from pkg import module`
  return {m for m in out if m.split(".")[0] in ("ipjax", "convert")}


def _graph() -> dict[str, set[str]]:
  files = sorted(ROOT.glob("ipjax/**/*.py")) + sorted(ROOT.glob("convert/*.py"))
  modules = {_module_name(p) for p in files}
  graph = {}
  for p in files:
    # Keep edges to real modules (drop `from pkg import function` names).
    graph[_module_name(p)] = {m for m in _imports(p) if m in modules}
  return graph


def _under(name: str, prefix: str) -> bool:
  return name == prefix or name.startswith(prefix + ".")


def forbidden_edges(graph: dict[str, set[str]]) -> list[str]:
  bad = []
  for importer, targets in sorted(graph.items()):
    for src, banned, why in FORBIDDEN:
      if not _under(importer, src):
        continue
      for t in sorted(targets):
        if any(_under(t, b) for b in banned):
          bad.append(f"{importer} -> {t}: {why}")
  return bad


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
  """Strongly connected components of more than one module (Tarjan)."""
  index, low, stack, on, out = {}, {}, [], set(), []

  def visit(v):
    index[v] = low[v] = len(index)
    stack.append(v)
    on.add(v)
    for w in sorted(graph.get(v, ())):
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


def _package(mod: str) -> str:
  """ipjax.data.records -> ipjax.data; top-level modules (ipjax.train) are their own package."""
  parts = mod.split(".")
  return ".".join(parts[:2])


def test_no_forbidden_import_direction():
  bad = forbidden_edges(_graph())
  assert not bad, "forbidden imports:\n  " + "\n  ".join(bad)


def test_no_import_cycles_between_modules_or_packages():
  graph = _graph()
  assert not cycles(graph), f"module import cycles: {cycles(graph)}"
  packages: dict[str, set[str]] = {}
  for mod, targets in graph.items():
    packages.setdefault(_package(mod), set()).update(_package(t) for t in targets if _package(t) != _package(mod))
  assert not cycles(packages), f"package import cycles: {cycles(packages)}"


@pytest.mark.parametrize("edge, expect", [
    ({"ipjax.train": {"convert.vggt"}}, "ipjax.train -> convert.vggt"),
    ({"ipjax.model.iperceive": {"ipjax.vlm.qwen3vl"}}, "ipjax.model.iperceive -> ipjax.vlm.qwen3vl"),
    ({"ipjax.inference": {"ipjax.train"}}, "ipjax.inference -> ipjax.train"),
])
def test_the_check_catches_a_forbidden_edge(edge, expect):
  assert any(line.startswith(expect) for line in forbidden_edges(edge))


def test_the_check_catches_a_cycle():
  assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]

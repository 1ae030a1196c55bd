"""The layering docs/README.md#layout describes, read from the source with ``ast``: the import graph
of ``rae_nwm_jax`` (module- and function-level imports) has no cycle and no arrow up the layer table
``LAYERS``; ``convert/`` is imported only by the runners, the API and the CLI; no module imports a
private name of another or hides imports behind a module-level ``__getattr__``. Encoders sit below
convert/ (also checked at run time), and the demo above the runners it composes."""

import ast
import subprocess
import sys
from pathlib import Path


def test_encoders_do_not_import_convert():
    code = ("import sys, rae_nwm_jax.encoders, rae_nwm_jax.encoders.encoder, rae_nwm_jax.encoders.rae_decoder\n"
            "print(sorted(m for m in sys.modules if m.startswith('rae_nwm_jax.convert')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[]"


def _imported(path: Path) -> set[str]:
    """Every module an ``import`` or ``from ... import`` in ``path`` names, at any depth of the file."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
    return names


def test_the_runners_never_import_the_demo():
    """The demo composes the runners (its command is ``rae_nwm_jax.demo.command``); no runner imports
    it back, at module level or inside a function."""
    package = Path(__file__).parents[1] / "rae_nwm_jax"
    runners = sorted((package / "runners").glob("*.py"))
    assert len(runners) > 5
    back = {p.name: sorted(m for m in _imported(p) if m == "rae_nwm_jax.demo" or m.startswith("rae_nwm_jax.demo."))
            for p in runners}
    assert not {k: v for k, v in back.items() if v}, back
    assert "rae_nwm_jax.runners" in _imported(package / "demo" / "command.py")


# ---------------------------------------------------------------------------------- the import graph
# docs/README.md#layout: data flows one way. Each row is one layer, lowest first; a module may import
# modules of its own layer and of the layers below, never above. Keys are the top-level names under
# rae_nwm_jax/ (a package or a module); the package's own __init__ is "".
LAYERS = (
    # small utilities anyone may import; they import nothing above them (configs/ are data: presets
    # and their loader)
    {"errors", "options", "folders", "hub", "locks", "outputs", "orbax_io", "geometry", "io_utils", "kernels",
     "precision", "runtime_choice", "torch_io", "configs"},
    {"nn", "data"},
    {"encoders"},
    {"model"},
    {"flow", "diffusion"},
    {"planning", "train", "prepare"},
    {"eval"},  # evaluates the planner, so above planning
    {"convert"},  # maps outside checkpoints onto the modules below; imported only per CONVERT_IMPORTERS
    {"api"},  # the public loaders, which the runners use
    {"runners", "serve"},
    {"demo"},  # composes the runners (its command: demo.command)
    {"cli", ""},  # the command line; the package's lazy public API
)
CONVERT_IMPORTERS = {"convert", "runners", "api", "cli"}
# The one module-level __getattr__ allowed: the package's lazy public API (PEP 562, so that
# `import rae_nwm_jax` and `rae-nwm --help` import no JAX); every name it serves is defined in the
# module it names, so it never stands in for a moved name.
LAZY_EXPORTS = "rae_nwm_jax"
PACKAGE = Path(__file__).parents[1] / "rae_nwm_jax"


def _modules() -> dict[str, tuple[Path, bool]]:
    """Every module of the package: dotted name -> (file, is a package's __init__)."""
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        init = parts[-1] == "__init__"
        out[".".join(parts[:-1] if init else parts)] = (path, init)
    return out


def import_graph() -> tuple[dict[str, set[str]], list[tuple[str, str]]]:
    """``(edges, private)``: the package modules each module imports (``import``/``from`` at module
    level or inside a function, relative ones resolved; ``from pkg import submodule`` counts as the
    submodule), and every ``(module, "target.name")`` where a module imports, or reads as an attribute
    of an imported module, a name starting with ``_`` from another package module."""
    modules = _modules()
    edges, private = {}, []
    for name, (path, init) in modules.items():
        tree, found, aliases = ast.parse(path.read_text()), set(), {}
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.name in modules:
                        found.add(a.name)
                        aliases[a.asname or a.name] = a.name
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    here = name.split(".") if init else name.split(".")[:-1]
                    base = ".".join(here[: len(here) - node.level + 1] + ([base] if base else []))
                if base not in modules:
                    continue
                for a in node.names:
                    target = f"{base}.{a.name}"
                    if target in modules:
                        found.add(target)
                        aliases[a.asname or a.name] = target
                    else:
                        found.add(base)
                        if a.name.startswith("_") and not a.name.startswith("__"):
                            private.append((name, target))
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
                    and node.attr.startswith("_") and not node.attr.startswith("__")):
                private.append((name, f"{aliases[node.value.id]}.{node.attr}"))
        edges[name] = found - {name}
    return edges, private


def _layer(module: str) -> int:
    top = module.split(".")[1] if "." in module else ""
    return next(i for i, layer in enumerate(LAYERS) if top in layer)


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while not component or component[-1] != v:
                component.append(stack.pop())
                on.discard(component[-1])
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_every_module_has_a_layer():
    tops = {m.split(".")[1] for m in _modules() if "." in m} | {""}
    listed = set().union(*LAYERS)
    assert tops == listed, (sorted(tops - listed), sorted(listed - tops))
    assert sum(len(layer) for layer in LAYERS) == len(listed)  # each in one layer


def test_the_import_graph_has_no_cycles():
    edges, _ = import_graph()
    assert len(edges) > 100 and sum(map(len, edges.values())) > 300  # the graph is really read
    assert _cycles(edges) == []


def test_no_module_imports_a_layer_above_its_own():
    edges, _ = import_graph()
    up = sorted(f"{m} -> {t}" for m, ts in edges.items() for t in ts if _layer(t) > _layer(m))
    assert up == [], "\n".join(up)


def test_only_the_runners_the_api_and_the_cli_import_convert():
    edges, _ = import_graph()
    bad = sorted(f"{m} -> {t}" for m, ts in edges.items() for t in ts
                 if t.startswith("rae_nwm_jax.convert") and m.split(".")[1] not in CONVERT_IMPORTERS)
    assert bad == [], "\n".join(bad)


def test_no_private_name_is_imported_from_another_module():
    _, private = import_graph()
    assert private == [], "\n".join(f"{m} uses {t}" for m, t in private)


def test_no_module_level_getattr_shims():
    """A module-level ``__getattr__`` hides where a name lives (and the import it makes) from readers
    and from this graph; only the package's lazy public API has one, serving names defined where it
    says."""
    modules = _modules()
    shims = sorted(m for m, (path, _) in modules.items()
                   if any(isinstance(n, ast.FunctionDef) and n.name == "__getattr__" for n in ast.parse(path.read_text()).body))
    assert shims == [LAZY_EXPORTS]
    exports = next(ast.literal_eval(n.value) for n in ast.parse(modules[LAZY_EXPORTS][0].read_text()).body
                   if isinstance(n, ast.Assign) and any(getattr(t, "id", "") == "_EXPORTS" for t in n.targets))
    for attr, module in exports.items():
        body = ast.parse(modules[module][0].read_text()).body
        defined = {n.name for n in body if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
        defined |= {t.id for n in body if isinstance(n, ast.Assign) for t in n.targets if isinstance(t, ast.Name)}
        assert attr in defined, f"rae_nwm_jax.{attr} is served from {module}, which does not define it"


def test_the_graph_sees_what_the_checks_need(tmp_path, monkeypatch):
    """The checks above would catch each kind of arrow: a function-level import up a layer, a relative
    import, a private name (imported, or read off an imported module) and a two-module cycle."""
    pkg = tmp_path / "rae_nwm_jax"
    for rel, text in {"__init__.py": "", "errors.py": "_x = 1\n", "model/__init__.py": "",
                      "model/a.py": "def f():\n    from rae_nwm_jax.eval import b\n",
                      "eval/__init__.py": "", "eval/b.py": "from . import c\nfrom rae_nwm_jax.errors import _x\n",
                      "eval/c.py": "import rae_nwm_jax.errors as e\nimport rae_nwm_jax.eval.b\ny = e._x\n"}.items():
        (pkg / rel).parent.mkdir(parents=True, exist_ok=True)
        (pkg / rel).write_text(text)
    monkeypatch.setattr(sys.modules[__name__], "PACKAGE", pkg)
    edges, private = import_graph()
    assert edges["rae_nwm_jax.model.a"] == {"rae_nwm_jax.eval.b"} and _layer("rae_nwm_jax.eval.b") > _layer(
        "rae_nwm_jax.model.a")
    assert edges["rae_nwm_jax.eval.b"] == {"rae_nwm_jax.eval.c", "rae_nwm_jax.errors"}
    assert _cycles(edges) == [["rae_nwm_jax.eval.b", "rae_nwm_jax.eval.c"]]
    assert sorted(private) == [("rae_nwm_jax.eval.b", "rae_nwm_jax.errors._x"),
                               ("rae_nwm_jax.eval.c", "rae_nwm_jax.errors._x")]

"""The layering the README describes: encoders sit below convert/ (conversion maps names and
layouts onto the encoders' modules, never the reverse), and the demo above the runners it composes."""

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

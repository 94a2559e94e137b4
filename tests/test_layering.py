"""The package's layers import downwards only: ``uatorchrl.modules`` (the TensorDict modules of
a policy) imports nothing from calibration, evaluation, the studies or training, at module level
or inside a function; ``uatorchrl.envs`` nothing from above it either. Read from the source with
``ast``, so a lazy import counts too."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "uatorchrl"
ABOVE = {
    "modules": ("uatorchrl.calibration", "uatorchrl.evaluation", "uatorchrl.studies",
                "uatorchrl.training"),
    "envs": ("uatorchrl.modules", "uatorchrl.calibration", "uatorchrl.evaluation",
             "uatorchrl.studies", "uatorchrl.training", "uatorchrl.policy"),
}  # fmt: skip


def _imports(path: Path) -> list[tuple[int, str]]:
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.lineno, node.module))
        elif isinstance(node, ast.Import):
            out.extend((node.lineno, a.name) for a in node.names)
    return out


@pytest.mark.parametrize("layer", list(ABOVE))
def test_a_layer_imports_nothing_above_it(layer):
    bad = [
        f"{p.relative_to(PKG.parent)}:{line} imports {mod}"
        for p in sorted((PKG / layer).glob("*.py"))
        for line, mod in _imports(p)
        if mod.startswith(ABOVE[layer])
    ]
    assert not bad, "\n".join(bad)

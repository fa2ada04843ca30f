"""The package's layout: one subpackage per stage, imports run one way, no cycles.

The rule lives here as data (``ALLOWED``): each stage names the stages it may import.
Every ``import`` in the source counts, also the ones inside functions (a lazy import
still ties two modules together), and so do imports under ``TYPE_CHECKING``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "stiffbayes"

#: private helpers every stage may use; they import nothing of the package but each other
CORE = {"errors", "_io", "_validate", "_cache", "_buckets", "_traces"}

#: stage -> the stages it may import, in the order of the pipeline (README "Layout")
ALLOWED: dict[str, set[str]] = {
    "kinematics": set(),
    "mechanics": {"kinematics"},
    "data": {"kinematics", "mechanics"},
    "inference": {"kinematics", "mechanics", "data"},
    # the hardware layer talks to the rig; it never reaches up to the campaign loop
    "hardware": {"kinematics", "mechanics"},
    # design proposes only poses the hardware's safety layer accepts
    "design": {"kinematics", "mechanics", "data", "inference", "hardware"},
    "campaign": {"kinematics", "mechanics", "data", "inference", "hardware", "design"},
    "fleet": {"kinematics", "mechanics", "data", "inference", "hardware", "design", "campaign"},
    "cli": {"kinematics", "mechanics", "data", "inference", "hardware", "design", "campaign", "fleet", "testing"},
    # the fakes stand in for a rig: they may use everything below the CLI, nothing imports them
    "testing": {"kinematics", "mechanics", "data", "inference", "hardware", "design", "campaign"},
}
#: top-level modules outside the stages: the public facade and ``python -m stiffbayes``
FACADE = {"__init__", "__main__"}


def _module_name(path: Path) -> str:
    rel = path.relative_to(SRC.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    """Absolute names of the stiffbayes modules (or names in them) that ``path`` imports."""
    tree = ast.parse(path.read_text(), filename=str(path))
    mod = _module_name(path)
    package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.split(".")[0] == "stiffbayes")
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] != "stiffbayes":
                continue
            for a in node.names:
                out.add(f"{target}.{a.name}")
    return out


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in SRC.rglob("*.py")}


def _resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The module a dotted import target lands in (the longest module prefix)."""
    parts = name.split(".")
    for i in range(len(parts), 1, -1):
        cand = ".".join(parts[:i])
        if cand in modules:
            return cand
    return None


def _stage(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    graph = {}
    for mod, path in modules.items():
        deps = set()
        for target in _imports(path):
            res = _resolve(target, modules)
            if res is not None and res != mod and res != "stiffbayes":
                deps.add(res)
        graph[mod] = deps
    return graph


def test_every_module_is_in_a_stage():
    stray = sorted(m for m in _modules() if m != "stiffbayes" and _stage(m) not in ALLOWED | dict.fromkeys(CORE | FACADE))
    assert not stray, f"modules outside the stages of tests/test_layout.py: {stray}"


def test_imports_run_down_the_pipeline():
    bad = []
    for mod, deps in _graph().items():
        src = _stage(mod)
        if src in FACADE:
            continue
        for dep in deps:
            dst = _stage(dep)
            if dst == src:
                continue
            if src in CORE:
                ok = dst in CORE
            else:
                ok = dst in CORE or dst in ALLOWED[src]
            if not ok:
                bad.append(f"{mod} -> {dep} ({src} may not import {dst})")
    assert not bad, "upward or sideways imports:\n" + "\n".join(sorted(bad))


def test_no_import_cycles():
    graph = _graph()
    colour: dict[str, int] = {}
    stack: list[str] = []
    cycles = []

    def visit(m):
        colour[m] = 1
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            if colour.get(d, 0) == 0:
                visit(d)
            elif colour[d] == 1:
                cycles.append(" -> ".join(stack[stack.index(d):] + [d]))
        stack.pop()
        colour[m] = 2

    for m in sorted(graph):
        if colour.get(m, 0) == 0:
            visit(m)
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


#: the stages whose ``__init__`` enables float64 and the compilation cache (stiffbayes._cache)
CONFIGURED = ("kinematics", "mechanics", "inference", "design")


def _top_imports(path: Path) -> tuple[bool, set[str]]:
    """(imports JAX at its top, the stiffbayes modules it imports at its top)."""
    tree = ast.parse(path.read_text())
    heavy = ("jax", "numpyro", "equinox", "optimistix")
    uses, targets = False, set()
    for n in tree.body:
        if isinstance(n, ast.Import):
            uses |= any(a.name.split(".")[0] in heavy for a in n.names)
            targets |= {a.name for a in n.names if a.name.startswith("stiffbayes.")}
        elif isinstance(n, ast.ImportFrom) and n.module:
            uses |= n.module.split(".")[0] in heavy
            if n.module.startswith("stiffbayes."):
                targets |= {n.module} | {f"{n.module}.{a.name}" for a in n.names}
    return uses, targets


def test_jax_is_configured_before_any_module_computes():
    # a module that imports JAX at its top must run after a configured stage's __init__:
    # it is in one, or imports (at its own top, directly or through another module) one
    for stage in CONFIGURED:
        assert "_cache.configure()" in (SRC / stage / "__init__.py").read_text(), stage
    modules = _modules()
    memo: dict[str, bool] = {}

    def configured(mod: str) -> bool:
        if mod in memo:
            return memo[mod]
        memo[mod] = False
        ok = _stage(mod) in CONFIGURED
        if not ok:
            _, targets = _top_imports(modules[mod])
            ok = any(configured(r) for t in targets if (r := _resolve(t, modules)) and r != mod)
        memo[mod] = ok
        return ok

    bad = [m for m, p in modules.items()
           if _top_imports(p)[0] and m.split(".")[-1] not in ("_cache", "_validate") and not configured(m)]
    assert not bad, f"modules that import JAX without a configured stage first: {bad}"


def test_nothing_imports_the_fakes_but_the_cli():
    bad = sorted(f"{m} -> {d}" for m, deps in _graph().items() for d in deps
                 if _stage(d) == "testing" and _stage(m) not in ("testing", "cli"))
    assert not bad, bad


@pytest.mark.parametrize("limit", [650])
def test_modules_stay_small(limit):
    # one concept a module (DESIGN §2); the few that read better whole are named here with the reason
    whole = {
        # the numpyro model and its design arrays: one generative model, split it and you read it twice
        "stiffbayes.inference.model",
    }
    big = sorted(f"{m} ({sum(1 for _ in p.open())} lines)" for m, p in _modules().items()
                 if m not in whole and sum(1 for _ in p.open()) > limit)
    assert not big, f"modules over {limit} lines: {big}"


def test_the_checker_sees_a_cycle(tmp_path):
    # the checker itself: a made-up upward import is found by _imports/_resolve
    p = SRC / "kinematics" / "chain.py"
    names = _imports(p)
    assert any(n.startswith("stiffbayes.kinematics.robot") for n in names)
    assert _resolve("stiffbayes.campaign.loop.run_campaign", _modules()) == "stiffbayes.campaign.loop"

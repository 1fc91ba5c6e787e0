import shutil
import subprocess

import pytest


@pytest.mark.skipif(shutil.which("ruff") is None, reason="ruff is installed with the test extra")
def test_ruff_is_clean(root):
    proc = subprocess.run(["ruff", "check", str(root)], capture_output=True, text=True, cwd=root)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_the_reference_docs_are_generated_from_the_code(root):
    from sumo_scaling.reference import reference_markdown

    page = root / "docs" / "reference.md"
    assert page.read_text(encoding="utf-8") == reference_markdown(), (
        "docs/reference.md is stale: python -m sumo_scaling.reference docs/reference.md"
    )


def test_every_setting_has_help_and_a_scenario_key_of_its_own():
    from sumo_scaling.scenario import OPTIONS

    keys = [o.scenario_key for o in OPTIONS]
    assert len(keys) == len(set(keys))
    flags_by_command = {}
    for o in OPTIONS:
        assert o.spec.help and o.kind
        flags_by_command.setdefault(o.group.path[0], []).append(o.flag)
    for flags in flags_by_command.values():
        named = [f for f in flags if f]
        assert len(named) == len(set(named))


def _imports(root):
    """Module -> the package modules it imports (at the top or inside functions)."""
    import ast

    pkg = root / "sumo_scaling"
    graph = {}
    for path in pkg.rglob("*.py"):
        name = ".".join(path.relative_to(root).with_suffix("").parts).removesuffix(".__init__")
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        deps = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join([*base, node.module] if node.module else base)
                for alias in node.names:
                    sub = f"{target}.{alias.name}"
                    deps.add(sub if (root / (sub.replace(".", "/") + ".py")).is_file() else target)
        graph[name] = deps - {name}
    return graph


def test_no_import_circles_and_the_halves_stay_apart(root):
    graph = _imports(root)
    modules = {m for m in graph if m.count(".") >= 2}  # core/calibration/fleet modules

    def reach(start):
        seen, todo = set(), [start]
        while todo:
            for dep in graph.get(todo.pop(), ()):
                if dep not in seen:
                    seen.add(dep)
                    todo.append(dep)
        return seen

    circles = sorted(m for m in modules if m in reach(m))
    assert not circles, f"modules in an import circle: {circles}"
    for module in modules:
        half = module.split(".")[1]
        for dep in graph[module]:
            assert dep.split(".")[1] in (half, "core"), f"{module} imports {dep}"

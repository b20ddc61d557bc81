"""The layering of the packages, read from every import statement with ast (issue 31).

No import cycles; the ROS-free core imports neither rclpy nor sim_bridge; sim_bridge imports
nothing of the nodes; no module imports another's underscore names; long modules say why.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ('mixcvar_ros', 'sim_bridge', 'msg_schemas')
# A module longer than this says on one of its first lines, in a '# Size:' comment, why.
MAX_LINES = 600
SIZE_NOTE = '# Size:'


def module_name(path: Path) -> str:
    """Return the dotted name of a source file of the repository."""
    parts = path.relative_to(REPO).with_suffix('').parts
    return '.'.join(parts[:-1] if parts[-1] == '__init__' else parts)


def sources() -> dict[str, Path]:
    """Return every module of the three packages by dotted name."""
    return {module_name(p): p for package in PACKAGES for p in sorted((REPO / package).rglob(
        '*.py'))}


MODULES = sources()


def imports(name: str) -> list[tuple[str, list[str]]]:
    """Return (module imported, names taken from it) for every import statement of a module.

    Function-level imports count as much as module-level ones.
    """
    path = MODULES[name]
    package = name if path.name == '__init__.py' else name.rpartition('.')[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(alias.name, []) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ''
            if node.level:
                anchor = package.split('.')
                anchor = anchor[:len(anchor) - node.level + 1]
                base = '.'.join(anchor + ([node.module] if node.module else []))
            found.append((base, [alias.name for alias in node.names]))
    return found


def targets(name: str) -> set[str]:
    """Return the repository modules a module imports (a submodule taken by name counts)."""
    out = set()
    for module, names in imports(name):
        for taken in names:
            if f'{module}.{taken}' in MODULES:
                out.add(f'{module}.{taken}')
        if module in MODULES:
            out.add(module)
    out.discard(name)
    return out


def test_no_import_cycles():
    graph = {name: targets(name) for name in MODULES}
    cycles, state = [], {}

    def visit(node, stack):
        state[node] = 'open'
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 'open':
                cycles.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt, stack)
        stack.pop()
        state[node] = 'done'

    for name in sorted(graph):
        if name not in state:
            visit(name, [])
    assert not cycles, 'import cycles:\n' + '\n'.join(' -> '.join(c) for c in cycles)


@pytest.mark.parametrize('layer, forbidden', [
    ('mixcvar_ros.core', ('rclpy', 'rcl_interfaces', 'std_msgs', 'sim_bridge',
                          'mixcvar_ros.nodes')),
    ('sim_bridge', ('rclpy', 'mixcvar_ros.nodes')),
])
def test_a_layer_does_not_import_what_is_above_it(layer, forbidden):
    wrong = [f'{name} imports {module}' for name in MODULES
             if name == layer or name.startswith(layer + '.')
             for module, _ in imports(name)
             if any(module == f or module.startswith(f + '.') for f in forbidden)]
    assert not wrong, '\n'.join(wrong)


def test_no_module_imports_another_modules_private_names():
    wrong = [f'{name}: from {module} import {taken}' for name in MODULES
             for module, names in imports(name) for taken in names
             if taken.startswith('_') and not taken.startswith('__') and module != name]
    assert not wrong, '\n'.join(wrong)


def test_long_modules_say_why_their_size_is_earned():
    files = [p for folder in (*PACKAGES, 'bench', 'tests') for p in (REPO / folder).rglob('*.py')]
    long = [f'{p.relative_to(REPO)}: {n} lines' for p in files
            if (n := len(p.read_text().splitlines())) > MAX_LINES
            and not any(line.startswith(SIZE_NOTE) for line in p.read_text().splitlines()[:5])]
    assert not long, f'over {MAX_LINES} lines without a {SIZE_NOTE!r} note:\n' + '\n'.join(long)

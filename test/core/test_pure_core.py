"""The core imports no ROS runtime and no message packages (style rule 1).

The core is every module of the package outside ``nodes/`` and ``launcher/``, found by
walking the package, not listed by hand. Each is imported in a fresh interpreter, and
its source is read too, so that an import of ROS hidden inside a function is caught.
"""
import ast
import json
import pkgutil
import subprocess
import sys
from pathlib import Path

import overlay_nodes

ROS_SHELLS = ('overlay_nodes.nodes', 'overlay_nodes.launcher')


def _core_modules() -> list[tuple[str, Path]]:
    root = Path(overlay_nodes.__file__).parent
    found = []
    for info in pkgutil.walk_packages([str(root)], prefix='overlay_nodes.'):
        if any(info.name == s or info.name.startswith(s + '.') for s in ROS_SHELLS):
            continue
        rel = Path(*info.name.split('.')[1:])
        path = root / rel / '__init__.py' if info.ispkg else root / rel.with_suffix('.py')
        found.append((info.name, path))
    return found


def _is_ros(module: str) -> bool:
    top = module.split('.')[0]
    return top == 'rclpy' or top.endswith('_msgs') or top.endswith('_srvs')


def test_the_walk_finds_the_core_packages():
    names = {name for name, _ in _core_modules()}
    for expected in ('overlay_nodes.tracking.tracker', 'overlay_nodes.registration.pnp',
                     'overlay_nodes.render.overlay', 'overlay_nodes.io.bagio',
                     'overlay_nodes.case', 'overlay_nodes.graph', 'overlay_nodes.settings'):
        assert expected in names
    assert not any(n.startswith(ROS_SHELLS) for n in names)


def test_core_modules_import_no_rclpy_or_messages():
    modules = [name for name, _ in _core_modules()]
    code = ('import importlib, json, sys\n'
            f'for m in {modules!r}: importlib.import_module(m)\n'
            'print(json.dumps(sorted(sys.modules)))')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         check=True).stdout
    loaded = json.loads(out.strip().splitlines()[-1])
    assert [m for m in loaded if _is_ros(m)] == []


def test_core_sources_name_no_ros_import_anywhere():
    offending = []
    for name, path in _core_modules():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                targets = [node.module or '']
            elif isinstance(node, ast.ImportFrom):   # relative: never into the shells
                base = name.split('.')[:len(name.split('.')) - node.level + (
                    1 if path.name == '__init__.py' else 0)]
                targets = ['.'.join(base + ([node.module] if node.module else []))]
            else:
                continue
            for target in targets:
                if _is_ros(target) or target.startswith(ROS_SHELLS):
                    offending.append(f'{name}:{node.lineno} imports {target}')
    assert offending == []

"""Checks that the setup works: real rclpy, the built case_msgs, and a ROS-free core.

These tests never skip: a broken setup must fail them. Run them in the ROS 2 environment
(`make test` sources scripts/ros_env.sh).
"""

import ast
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_rclpy_node_can_be_created():
    import rclpy
    from std_msgs.msg import String

    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = rclpy.create_node('case_setup_check', context=context)
        try:
            pub = node.create_publisher(String, 'case_setup_check', 1)
            assert pub.topic_name == '/case_setup_check'
            assert node.get_name() == 'case_setup_check'
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=context)


def test_case_msgs_action_round_trips():
    from case_msgs.msg import Action
    from rclpy.serialization import deserialize_message, serialize_message

    msg = Action()
    msg.header.stamp.sec = 12
    msg.header.stamp.nanosec = 345
    msg.header.frame_id = 'craft_world'
    msg.episode_id = 7
    msg.step = 4_000_000_000  # uint32
    msg.action = 255  # uint8

    data = serialize_message(msg)
    # CDR: a 4-byte encapsulation header, then the fields (the frame id's text inside).
    assert isinstance(data, bytes) and data[:4] == b"\x00\x01\x00\x00"
    assert b"craft_world" in data
    back = deserialize_message(data, Action)
    assert back == msg
    assert (back.episode_id, back.step, back.action) == (7, 4_000_000_000, 255)
    assert back.header.frame_id == 'craft_world'

    # Kilted checks field types and ranges only when asked (or ROS_PYTHON_CHECK_FIELDS=1).
    with pytest.raises(AssertionError):
        Action(action=256, check_fields=True)  # out of range for uint8


BLOCK_ROS = textwrap.dedent('''
    import importlib.abc
    import sys

    class BlockROS(importlib.abc.MetaPathFinder):
        def find_spec(self, fullname, path=None, target=None):
            top = fullname.split('.')[0]
            if top == 'rclpy' or top.endswith('_msgs'):
                raise ImportError(f'{fullname} is blocked: the core must not need ROS')
            return None

    sys.meta_path.insert(0, BlockROS())
    for name in list(sys.modules):
        top = name.split('.')[0]
        if top == 'rclpy' or top.endswith('_msgs'):
            del sys.modules[name]

    import {module}
    assert not any(
        m.split('.')[0] == 'rclpy' or m.split('.')[0].endswith('_msgs') for m in sys.modules
    )
    print('imported', {module}.__name__)
''')


# The cores, and the ROS-free logic behind the nodes that lives in them.
def _core_modules() -> list[str]:
    """Every module of the two packages outside their ros/ adapters, found on disk, so a
    new core module is checked without anyone listing it."""
    out = []
    for pkg in ('craft_sim', 'case_agent'):
        base = Path(REPO) / pkg / pkg
        for path in sorted(base.rglob('*.py')):
            rel = path.relative_to(base).with_suffix('')
            if rel.parts[0] == 'ros':
                continue
            parts = [pkg, *rel.parts]
            if parts[-1] == '__init__':
                parts = parts[:-1]
            out.append('.'.join(parts))
    return out


CORE_MODULES = _core_modules()


@pytest.mark.parametrize('module', CORE_MODULES)
def test_core_imports_without_ros(module):
    # A subprocess, so that nothing this test process imported counts; the parent's
    # environment is passed on whole (the ROS wheels' bootstrapper needs LD_LIBRARY_PATH).
    proc = subprocess.run(
        [sys.executable, '-c', BLOCK_ROS.replace('{module}', module)],
        cwd=REPO, env=dict(os.environ), capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert f'imported {module}' in proc.stdout


# craft_sim's core in layers, each importing only the ones below it (and never ROS, above).
LAYERS = ('world', 'oneshot', 'data')


def test_the_core_modules_cover_every_layer():
    for layer in LAYERS:
        assert f'craft_sim.{layer}' in CORE_MODULES
        assert any(m.startswith(f'craft_sim.{layer}.') for m in CORE_MODULES), layer


def _imports(path: Path, module: str) -> set[str]:
    """The modules a file imports anywhere (function bodies included), made absolute."""
    package = module.split('.') if path.name == '__init__.py' else module.split('.')[:-1]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ''
            if node.level:
                base = '.'.join(package[:len(package) - node.level + 1] + ([base] if base else []))
            out.add(base)
            out.update(f'{base}.{alias.name}' for alias in node.names)
    return out


@pytest.mark.parametrize('module', [m for m in CORE_MODULES if m.startswith('craft_sim')])
def test_craft_sim_layers_import_only_downwards(module):
    parts = module.split('.')
    path = Path(REPO) / 'craft_sim' / Path(*parts)
    path = path / '__init__.py' if path.is_dir() else path.with_suffix('.py')
    layer = parts[1] if len(parts) > 1 and parts[1] in LAYERS else None
    # What a module may not import: case_agent and ROS always; the layers above its own.
    above = LAYERS[LAYERS.index(layer) + 1:] if layer else LAYERS
    if len(parts) == 1:  # the package's own __init__ re-exports the world's names
        above = LAYERS[1:]
    banned = ['case_agent', 'craft_sim.ros', *(f'craft_sim.{a}' for a in above)]
    bad = sorted(name for name in _imports(path, module)
                 if any(name == b or name.startswith(b + '.') for b in banned))
    assert not bad, f'{module} imports {bad}'

"""The core modules import no ROS runtime and no message packages (style rule 1)."""
import json
import subprocess
import sys

CORE = ['overlay_nodes.geometry', 'overlay_nodes.imaging', 'overlay_nodes.case',
        'overlay_nodes.tracking', 'overlay_nodes.registration', 'overlay_nodes.raster',
        'overlay_nodes.overlay', 'overlay_nodes.bagio', 'overlay_nodes.replay',
        'overlay_nodes.sync', 'overlay_nodes.calibration', 'overlay_nodes.synthetic.surgery',
        'overlay_nodes.evaluation.report', 'overlay_nodes.launch',
        'overlay_nodes.registration.silhouette', 'overlay_nodes.registration.single',
        'overlay_nodes.synthetic.cases', 'overlay_nodes.evaluation.register_cases',
        'overlay_nodes.evaluation.cases_eval', 'overlay_nodes.evaluation.tune',
        'overlay_nodes.cue_quality', 'overlay_nodes.resume_state', 'overlay_nodes.participants',
        'overlay_nodes.prefork', 'overlay_nodes.restarts']


def test_core_imports_no_rclpy_or_messages():
    code = ('import importlib, json, sys\n'
            f'for m in {CORE!r}: importlib.import_module(m)\n'
            'print(json.dumps(sorted(sys.modules)))')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         check=True).stdout
    loaded = json.loads(out.strip().splitlines()[-1])
    ros = [m for m in loaded if m.split('.')[0] == 'rclpy' or m.split('.')[0].endswith('_msgs')]
    assert ros == []

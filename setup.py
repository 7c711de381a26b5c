"""ament_python package of the overlay node graph (installable with pip or colcon)."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'overlay_nodes'

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(include=[PACKAGE, f'{PACKAGE}.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', [f'resource/{PACKAGE}']),
        (f'share/{PACKAGE}', ['package.xml']),
        (f'share/{PACKAGE}/config', glob('config/*')),
    ],
    python_requires='>=3.10',
    zip_safe=True,
    maintainer='overlay_nodes developers',
    description='AR overlay for navigated prostatectomy as a ROS 2 node graph',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'overlay-launch = overlay_nodes.launcher.cli:main',
            'overlay-ingest = overlay_nodes.nodes.ingest:main',
            'overlay-tracker = overlay_nodes.nodes.tracker:main',
            'overlay-registration = overlay_nodes.nodes.registration:main',
            'overlay-compositor = overlay_nodes.nodes.compositor:main',
            'overlay-recorder = overlay_nodes.nodes.recorder:main',
            'overlay-console = overlay_nodes.nodes.console:main',
            'overlay-init = overlay_nodes.nodes.init_page:main',
            'overlay-make-surgery = overlay_nodes.synthetic.cli:main',
            'overlay-report = overlay_nodes.evaluation.report:main',
            'overlay-make-cases = overlay_nodes.synthetic.cases_cli:main',
            'overlay-register-cases = overlay_nodes.evaluation.register_cases:main',
            'overlay-evaluate-cases = overlay_nodes.evaluation.cases_eval:main',
            'overlay-tune = overlay_nodes.evaluation.tune:main',
        ],
    },
)

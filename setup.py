"""Build script of the mixcvar_ros ament_python package (colcon build / pip install)."""

import ast
from glob import glob
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = 'mixcvar_ros'
HERE = Path(__file__).resolve().parent


def read_pins(path: Path) -> dict[str, list[str]]:
    """Read constraints.txt: '# [section]' headers group the pinned requirements."""
    sections: dict[str, list[str]] = {}
    current = None
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if line.startswith('# [') and ']' in line:
            current = line[3:line.index(']')]
            sections[current] = []
        elif line and not line.startswith('#'):
            sections[current].append(line)
    return sections


def read_executables(path: Path) -> dict[str, str]:
    """Read EXECUTABLES from mixcvar_ros/executables.py without importing the package."""
    tree = ast.parse(path.read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and node.targets[0].id == 'EXECUTABLES':
            return ast.literal_eval(node.value)
    raise RuntimeError(f'no EXECUTABLES in {path}')


pins = read_pins(HERE / 'constraints.txt')
executables = read_executables(HERE / PACKAGE / 'executables.py')

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(include=['mixcvar_ros*', 'sim_bridge*', 'msg_schemas*']),
    package_data={'msg_schemas': ['*.md']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config',
         sorted(glob('config/*.yaml')) + ['config/foxglove_layout.json']),
        ('share/' + PACKAGE + '/config/deploy', sorted(glob('config/deploy/*.yaml'))),
    ],
    python_requires='>=3.10',
    install_requires=pins['core'],
    # deploy: the controller with onnxruntime and no torch; train: everything else (the
    # suite needs it, so test includes it); cluster: the experiment runner's Ray backend.
    extras_require={'deploy': pins['deploy'], 'train': pins['train'] + pins['deploy'],
                    'ros-wheels': pins['ros-wheels'],
                    'test': pins['train'] + pins['deploy'] + pins['test'],
                    'cluster': pins['cluster']},
    zip_safe=True,
    maintainer='mixcvar_ros maintainers',
    maintainer_email='maintainers@mixcvar-ros.org',
    description='Risk-averse CVaR policy gradient with mixture policies on ROS 2 Jazzy.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [f'{name} = {target}' for name, target in executables.items()],
    },
)

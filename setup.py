"""Build script of the mixcvar_ros ament_python package (colcon build / pip install)."""

import ast
from glob import glob
from pathlib import Path

from setuptools import find_packages, setup
from setuptools.command.build_py import build_py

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


def read_constant(path: Path, name: str) -> str:
    """Read a string constant from a module without importing the package."""
    tree = ast.parse(path.read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and getattr(node.targets[0], 'id', None) == name:
            return ast.literal_eval(node.value)
    raise RuntimeError(f'no {name} in {path}')


class BuildWithPth(build_py):
    """Also put mixcvar_gymnasium.pth at the top of the build (site-packages once installed).

    It registers the mixcvar/* ids with gymnasium on `import gymnasium`
    (mixcvar_ros/gymnasium_plugin.py): gymnasium 1.4 has no plugin entry points.
    """

    def run(self):
        """Build the packages, then write the .pth beside them."""
        super().run()
        plugin = HERE / PACKAGE / 'gymnasium_plugin.py'
        pth = Path(self.build_lib) / read_constant(plugin, 'PTH_NAME')
        pth.write_text(read_constant(plugin, 'PTH_LINE'))

    def get_outputs(self, include_bytecode=1):
        """List the .pth too, so that the wheel and the install record carry it."""
        plugin = HERE / PACKAGE / 'gymnasium_plugin.py'
        return [*super().get_outputs(include_bytecode),
                str(Path(self.build_lib) / read_constant(plugin, 'PTH_NAME'))]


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
    cmdclass={'build_py': BuildWithPth},
    entry_points={
        'console_scripts': [f'{name} = {target}' for name, target in executables.items()],
    },
)

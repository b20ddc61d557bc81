"""The ament linters of the ament_python template: flake8 and pep257 (copyright skipped)."""

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# Our Python sources; never the virtualenv or build trees that may sit in the checkout.
SOURCES = ['mixcvar_ros', 'sim_bridge', 'msg_schemas', 'tests', 'bench', 'setup.py']


@pytest.fixture(autouse=True)
def in_repo(monkeypatch):
    """Run the linters from the repository root, as `colcon test` would."""
    monkeypatch.chdir(REPO)


@pytest.mark.linter
def test_flake8():
    from ament_flake8.main import main_with_errors
    rc, errors = main_with_errors(argv=[p for p in SOURCES if (REPO / p).exists()])
    assert rc == 0, f'Found {len(errors)} code style errors / warnings:\n' + '\n'.join(errors)


@pytest.mark.linter
def test_pep257():
    from ament_pep257.main import main
    # We write the summary on the docstring's first line (PEP 257, as numpy, CORL and rosbags
    # do) rather than ament's second-line style, hence D213 off.
    rc = main(argv=[p for p in SOURCES if (REPO / p).exists()] + ['--add-ignore', 'D213'])
    assert rc == 0, 'Found code style errors / warnings'


@pytest.mark.linter
@pytest.mark.skip(reason='ament_copyright is not published as a PyPI wheel for Jazzy; the '
                         'license (Apache-2.0) is declared in package.xml instead of per file')
def test_copyright():
    from ament_copyright.main import main
    assert main(argv=['.', 'test']) == 0

"""Conformance: colcon builds the package into the layout `ros2 run` and `ros2 launch` use."""

import glob
import os
import shutil
import subprocess
import sysconfig

from poppet_valve_ros.launcher import ros_environment
import pytest

from test_entry_points import check_help_or_placeholder
from test_entry_points import EXECUTABLES
from test_entry_points import HELP_TIMEOUT

PACKAGE = 'poppet_valve_ros'
#: Root of the package sources (the repository).
PACKAGE_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: What is not a source of the package: environments, build products, results, VCS.
IGNORED = shutil.ignore_patterns('.venv', '.git', 'build', 'install', 'log', 'results',
                                 '__pycache__', '*.egg-info', '.pytest_cache')
#: Time colcon gets to build the package [s].
BUILD_TIMEOUT = 600.0


@pytest.fixture(scope='module')
def workspace(tmp_path_factory):
    """
    Build the package with colcon in a temporary workspace.

    Returns
    -------
    pathlib.Path
        The workspace: ``src/``, ``build/``, ``install/``, ``log/``.

    """
    colcon = os.path.join(sysconfig.get_path('scripts'), 'colcon')
    assert os.path.isfile(colcon), 'colcon is not installed in this environment: %s' % colcon
    ws = tmp_path_factory.mktemp('colcon_ws')
    shutil.copytree(PACKAGE_ROOT, ws / 'src' / PACKAGE, ignore=IGNORED)
    env = ros_environment()
    env['COLCON_HOME'] = str(ws / '.colcon')  # no user defaults or mixins
    for var in ('AMENT_PREFIX_PATH', 'COLCON_PREFIX_PATH', 'CMAKE_PREFIX_PATH'):
        env.pop(var, None)
    result = subprocess.run(
        [colcon, '--log-base', str(ws / 'log'), 'build', '--base-paths', str(ws / 'src'),
         '--build-base', str(ws / 'build'), '--install-base', str(ws / 'install'),
         '--event-handlers', 'console_direct-'],
        cwd=ws, env=env, capture_output=True, text=True, timeout=BUILD_TIMEOUT)
    assert result.returncode == 0, (
        'colcon build failed:\n%s\n%s' % (result.stdout, result.stderr))
    return ws


def _prefix(workspace):
    """Return the install prefix of the package (isolated layout)."""
    return workspace / 'install' / PACKAGE


@pytest.mark.slow
def test_built_as_ament_python_package(workspace):
    # colcon-ros (with catkin-pkg) identified a ROS package of build type ament_python:
    # only its build task installs the ament_prefix_path hook.
    log = (workspace / 'log' / 'latest_build' / 'logger_all.log').read_text()
    assert 'ros.ament_python' in log
    hook = _prefix(workspace) / 'share' / PACKAGE / 'hook' / 'ament_prefix_path.dsv'
    assert hook.is_file()


@pytest.mark.slow
def test_executables_installed_for_ros2_run(workspace):
    lib = _prefix(workspace) / 'lib' / PACKAGE
    installed = sorted(p.name for p in lib.iterdir() if os.access(p, os.X_OK))
    assert installed == sorted(EXECUTABLES)


@pytest.mark.slow
@pytest.mark.parametrize('name', sorted(EXECUTABLES))
def test_installed_executable_answers_help(workspace, name):
    """Run an installed executable the way `ros2 run` would, from the install prefix."""
    prefix = _prefix(workspace)
    env = ros_environment()
    site = glob.glob(str(prefix / 'lib' / 'python3*' / 'site-packages'))
    assert len(site) == 1
    env['PYTHONPATH'] = site[0]
    env['AMENT_PREFIX_PATH'] = str(prefix)
    # Run from elsewhere, so that the sources in the working directory do not shadow it.
    result = subprocess.run([str(prefix / 'lib' / PACKAGE / name), '--help'], env=env,
                            cwd=workspace, capture_output=True, text=True,
                            stdin=subprocess.DEVNULL, timeout=HELP_TIMEOUT)
    check_help_or_placeholder(name, (result.returncode, result.stdout, result.stderr))


@pytest.mark.slow
def test_ament_index_marker_and_package_xml(workspace):
    share = _prefix(workspace) / 'share'
    assert (share / 'ament_index' / 'resource_index' / 'packages' / PACKAGE).is_file()
    installed = (share / PACKAGE / 'package.xml').read_text()
    with open(os.path.join(PACKAGE_ROOT, 'package.xml')) as source:
        assert installed == source.read()


@pytest.mark.slow
def test_config_and_launch_files_installed(workspace):
    share = _prefix(workspace) / 'share' / PACKAGE
    for folder, patterns in (('config', ('*.yaml', '*.dbc')), ('launch', ('*.launch.py',))):
        sources = sorted(os.path.basename(p) for pattern in patterns
                         for p in glob.glob(os.path.join(PACKAGE_ROOT, folder, pattern)))
        installed = sorted(p.name for p in (share / folder).iterdir()) \
            if (share / folder).is_dir() else []
        assert installed == sources, folder
    assert (share / 'launch' / 'poppet_valve.launch.py').is_file()

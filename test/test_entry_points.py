"""The console scripts that `ros2 run` starts are installed and answer ``--help``."""

import importlib.metadata
import os
import sysconfig

from poppet_valve_ros.testing.rig import run_ros_process
import pytest

#: The executables of the package (setup.py console_scripts), name -> module:function.
EXECUTABLES = {
    'valve_sim': 'poppet_valve_ros.firmware.valve_sim:main',
    'can_bridge': 'poppet_valve_ros.nodes.can_bridge:main',
    'controller': 'poppet_valve_ros.nodes.controller:main',
    'ilc': 'poppet_valve_ros.nodes.ilc:main',
    'valve_host': 'poppet_valve_ros.nodes.valve_host:main',
    'experiment': 'poppet_valve_ros.experiment.experiment:main',
}
#: Time an executable gets to answer ``--help`` [s] (a node may import rclpy first).
HELP_TIMEOUT = 60.0


def check_help_or_placeholder(name, result):
    """
    Assert that an executable either printed its usage or said it is not implemented yet.

    Parameters
    ----------
    name : str
        Executable name, for messages.
    result : tuple of (int, str, str)
        Exit status, stdout and stderr of ``<name> --help``.

    """
    returncode, out, err = result
    text = (out + err).lower()
    if returncode == 0:
        assert 'usage' in text, '%s --help exited 0 without a usage line:\n%s' % (name, text)
    else:
        assert 'not implemented yet' in err.lower() and 'usage' in text, (
            '%s --help exited %d without usage and a "not implemented" message:\n%s%s'
            % (name, returncode, out, err))


def run_help(path):
    """
    Run ``<path> --help`` with the ROS network hygiene of the launcher.

    Parameters
    ----------
    path : str
        Executable to run.

    Returns
    -------
    tuple of (int, str, str)
        Exit status, stdout and stderr.

    """
    try:
        return run_ros_process([path, '--help'], HELP_TIMEOUT)
    except TimeoutError as error:
        pytest.fail('%s --help: %s' % (path, error))


def test_entry_points_declared():
    dist = importlib.metadata.distribution('poppet_valve_ros')
    scripts = {ep.name: ep.value for ep in dist.entry_points if ep.group == 'console_scripts'}
    assert scripts == EXECUTABLES


@pytest.mark.parametrize('name', sorted(EXECUTABLES))
def test_console_script_installed_and_answers_help(name):
    path = os.path.join(sysconfig.get_path('scripts'), name)
    assert os.path.isfile(path) and os.access(path, os.X_OK), '%s is not installed' % path
    check_help_or_placeholder(name, run_help(path))

"""Hermetic test harness: ROS network hygiene, network namespaces, vcan, leak checks."""

import faulthandler
import gc
import json
import os
import sys
import time

from poppet_valve_ros import launcher
import pytest

# Before anything imports rclpy (neither pytest nor launcher does): discovery on this
# host only, in a domain of this run. A valid ROS_DOMAIN_ID set by the caller (make test,
# .ci/run) is kept; a missing or invalid one is replaced by one derived from the pid.
_ROS_ENV = launcher.ros_environment()
os.environ[launcher.DISCOVERY_RANGE_VAR] = _ROS_ENV[launcher.DISCOVERY_RANGE_VAR]
os.environ[launcher.DOMAIN_ID_VAR] = _ROS_ENV[launcher.DOMAIN_ID_VAR]

NetNamespace = launcher.NetNamespace

#: Root of the package (the repository): the ament linters check the working directory.
PACKAGE_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: SocketCAN channel the vcan tests use.
VCAN_CHANNEL = 'vcan0'
#: IFF_UP bit of /sys/class/net/<dev>/flags (linux/if.h).
_IFF_UP = 0x1


def pytest_collection_modifyitems(config, items):
    """
    Run the linter tests first, the rest in their order.

    flake8 checks files in a pool of forked worker processes; a fork of a process whose
    DDS and reader threads run (after the first rclpy test) can deadlock in the child, and
    it did (a hung test_flake8). Before any rclpy test the process has one thread.
    """
    items.sort(key=lambda item: item.get_closest_marker('linter') is None)


@pytest.fixture(autouse=True)
def _linters_run_in_package_root(request, monkeypatch):
    """Run the ament linter tests from the package root, wherever pytest was started."""
    if request.node.get_closest_marker('linter') is not None:
        monkeypatch.chdir(PACKAGE_ROOT)


@pytest.fixture(autouse=True)
def check_unclosed_virtual_channel():
    """
    Fail a test that leaves a python-can ``virtual`` channel open.

    In the spirit of python-can's test/conftest.py. python-can is looked at only if the
    test imported its virtual interface.
    """
    yield
    virtual = sys.modules.get('can.interfaces.virtual')
    if virtual is None:
        return
    leaked = sorted(str(channel) for channel in virtual.channels)
    virtual.channels.clear()  # do not blame the next test
    assert not leaked, ('%d unclosed python-can virtual channel(s): %s; call bus.shutdown()'
                        % (len(leaked), ', '.join(leaked)))


@pytest.fixture
def context():
    """Yield an rclpy context of one test (initialised, shut down afterwards)."""
    import rclpy   # here, not at the top: the ROS environment above comes first
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    # rclpy objects the test left in reference cycles (a traceback holding a node) are
    # finalised now, while their context lives; a node finalised by a later collection,
    # after the shutdown, made Fast DDS spin with the GIL held.
    gc.collect()
    rclpy.try_shutdown(context=ctx)


@pytest.fixture
def ros():
    """Initialise rclpy's default context for one test; collect, then shut it down."""
    import rclpy
    rclpy.init()
    yield
    gc.collect()        # as in ``context``: finalise the test's leftovers while it lives
    rclpy.try_shutdown()


@pytest.fixture
def netns():
    """
    Yield an open :class:`~poppet_valve_ros.launcher.NetNamespace`, closed afterwards.

    Skips where private network namespaces cannot be made (not root, no unshare).
    """
    reason = NetNamespace.unavailable_reason()
    if reason is not None:
        pytest.skip('cannot make a private network namespace: %s' % reason)
    with NetNamespace() as namespace:
        yield namespace


@pytest.fixture
def vcan():
    """Yield the name of the ``vcan0`` SocketCAN channel if it exists and is up."""
    path = '/sys/class/net/%s' % VCAN_CHANNEL
    hint = ('on Linux as root: modprobe vcan; ip link add dev %s type vcan; '
            'ip link set up %s' % (VCAN_CHANNEL, VCAN_CHANNEL))
    if not os.path.isdir(path):
        pytest.skip('%s not present (%s)' % (VCAN_CHANNEL, hint))
    with open(os.path.join(path, 'flags')) as flags:
        if not int(flags.read().strip(), 16) & _IFF_UP:
            pytest.skip('%s is down (ip link set up %s)' % (VCAN_CHANNEL, VCAN_CHANNEL))
    return VCAN_CHANNEL


# -- reliability figures: every reliability test records the figure it measured ---------

#: Stash key of the figures recorded in this session.
_FIGURES = pytest.StashKey[list]()
#: Stash key of each test's outcome (node id -> 'passed' | 'failed' | 'skipped').
_OUTCOMES = pytest.StashKey[dict]()


def pytest_addoption(parser):
    """Add ``--reliability-json PATH``: write the run's reliability figures to a file."""
    parser.addoption('--reliability-json', metavar='PATH', default=None,
                     help='write the reliability figures of this run as JSON (the source '
                     'of the table in doc/reliability.md: doc/generate.py)')


#: Stash key of the watchdog's stream: the terminal's stderr, outside pytest's capture.
_WATCHDOG_STREAM = pytest.StashKey[object]()
#: A test still running this long after its start is ended by the watchdog [s]: beyond the
#: ``timeout`` of pytest.ini (300 s), which pytest-timeout's thread cannot enforce on a hang
#: that holds the GIL; a test with a ``timeout`` mark of its own gets as much beyond that.
WATCHDOG_SECONDS = 420.0


def pytest_configure(config):
    """Make the stores of the reliability table and the watchdog's stream."""
    config.stash[_FIGURES] = []
    config.stash[_OUTCOMES] = {}
    capture = config.pluginmanager.getplugin('capturemanager')
    if capture is not None:
        with capture.global_and_fixture_disabled():
            config.stash[_WATCHDOG_STREAM] = open(os.dup(sys.stderr.fileno()), 'w')
    else:
        config.stash[_WATCHDOG_STREAM] = sys.stderr


def pytest_unconfigure(config):
    """Close the watchdog's stream."""
    stream = config.stash.get(_WATCHDOG_STREAM, None)
    if stream is not None and stream is not sys.stderr:
        stream.close()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """
    End the run, with every thread's Python stack, if a test hangs past the watchdog.

    pytest-timeout's thread is Python and needs the GIL; a hang in C code that holds it (a
    DDS entity finalised after its context's shutdown spins so) starves that thread and
    the run hangs until CI kills it, silent. faulthandler's watchdog is a C thread: it dumps
    the stacks without the GIL and exits the process.
    """
    marker = item.get_closest_marker('timeout')     # a longer pytest-timeout of its own
    seconds = WATCHDOG_SECONDS if marker is None or not marker.args else max(
        WATCHDOG_SECONDS, float(marker.args[0]) + WATCHDOG_SECONDS - 300.0)
    faulthandler.dump_traceback_later(seconds, exit=True,
                                      file=item.config.stash[_WATCHDOG_STREAM])
    try:
        yield
    finally:
        faulthandler.cancel_dump_traceback_later()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """Keep each test's outcome for the reliability table (a failure in any phase wins)."""
    outcome = yield
    report = outcome.get_result()
    outcomes = item.config.stash[_OUTCOMES]
    if report.failed or report.skipped or (report.when == 'call' and report.passed):
        if outcomes.get(item.nodeid) != 'failed':
            outcome_name = report.outcome
            if hasattr(report, 'wasxfail'):
                outcome_name = 'xfailed' if report.skipped else 'XPASS'
            outcomes[item.nodeid] = outcome_name


@pytest.fixture
def reliability_figure(request, capsys):
    """
    Return ``record(number, what, measured, limit)`` for the reliability table.

    ``number`` is the case's row in doc/reliability.md (1..11), ``what`` the case, ``measured``
    the figure (text with units) and ``limit`` what it must satisfy. The row is printed at
    once (outside the capture) and again in the table at the end of the run.
    """
    def record(number, what, measured, limit):
        row = {'number': int(number), 'what': str(what), 'measured': str(measured),
               'limit': str(limit), 'nodeid': request.node.nodeid}
        request.config.stash[_FIGURES].append(row)
        with capsys.disabled():
            print('\n[reliability %d] %s: %s (limit: %s)' % (row['number'], row['what'],
                                                             row['measured'], row['limit']))
    return record


def _reliability_rows(config):
    """Return the figures of this run, by case number, each with its test's outcome."""
    outcomes = config.stash[_OUTCOMES]
    return [dict(row, outcome=outcomes.get(row['nodeid'], 'running'))
            for row in sorted(config.stash[_FIGURES], key=lambda r: r['number'])]


def pytest_sessionfinish(session, exitstatus):
    """Write the reliability figures to ``--reliability-json`` when it is given."""
    path = session.config.getoption('--reliability-json')
    rows = _reliability_rows(session.config)
    if path is None or not rows:
        return
    data = {'_source': 'pytest --reliability-json (make reliability), run of %s, exit '
                       'status %d' % (time.strftime('%Y-%m-%d'), exitstatus),
            'rows': rows}
    with open(path, 'w', encoding='utf-8') as stream:
        json.dump(data, stream, indent=1)
        stream.write('\n')


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    """Print the reliability figures of this run as one Markdown table."""
    rows = _reliability_rows(config)
    if not rows:
        return
    write = terminalreporter.write_line
    terminalreporter.section('reliability figures')
    write('| # | case | measured | limit | test |')
    write('|---|---|---|---|---|')
    for row in rows:
        write('| %d | %s | %s | %s | %s |' % (
            row['number'], row['what'], row['measured'], row['limit'], row['outcome']))


@pytest.fixture(autouse=True)
def check_no_leaked_bridge_reader():
    """
    Fail a test that leaves a can_bridge reader thread running (a node never destroyed).

    A leaked reader spins on its closed bus for the rest of the session, and a forked child
    (subprocess) of a process with busy threads can deadlock before its exec.
    """
    import threading
    before = {t.ident for t in threading.enumerate() if t.name == 'can_bridge_reader'}
    yield
    deadline = time.monotonic() + 2.0
    while True:
        leaked = [t for t in threading.enumerate()
                  if t.name == 'can_bridge_reader' and t.ident not in before and t.is_alive()]
        if not leaked or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    assert not leaked, ('%d can_bridge reader thread(s) still running: destroy the node '
                        '(node.destroy_node())' % len(leaked))

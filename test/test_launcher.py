"""Tests of the process launcher: ROS environment guard and private network namespaces."""

import json
import os
import subprocess
import sys
import textwrap
import time

from poppet_valve_ros import launcher
from poppet_valve_ros.launcher import NetNamespace
from poppet_valve_ros.launcher import RosEnvironmentError
from poppet_valve_ros.launcher import ros_environment
from poppet_valve_ros.launcher import spawn_ros_process
import pytest

#: Prints the two ROS network variables of its environment as JSON.
PRINT_ENV = ('import json, os; print(json.dumps({k: os.environ.get(k) for k in '
             '("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID")}))')
#: Time a helper process gets to finish [s].
PROCESS_TIMEOUT = 30.0
#: Administratively scoped IPv4 group and port of the multicast test.
MCAST_GROUP = '239.255.74.1'
MCAST_PORT = 47_101


def _touch_cmd(path):
    """Return a command that creates a file: proof that a process was started."""
    return [sys.executable, '-c', 'open(%r, "w").close()' % str(path)]


def test_ros_environment_sets_localhost_and_domain():
    env = ros_environment(base={'PATH': '/usr/bin', 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET'},
                          domain_id=42)
    assert env == {'PATH': '/usr/bin', 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
                   'ROS_DOMAIN_ID': '42'}


def test_ros_environment_keeps_valid_domain_and_replaces_invalid():
    assert ros_environment(base={'ROS_DOMAIN_ID': '17'})['ROS_DOMAIN_ID'] == '17'
    for bad in ('', '0', 'abc', '500'):
        domain = int(ros_environment(base={'ROS_DOMAIN_ID': bad})['ROS_DOMAIN_ID'])
        assert domain == launcher.default_domain_id()
        assert 1 <= domain <= 100


def test_ros_environment_does_not_modify_base():
    base = {'ROS_DOMAIN_ID': '3'}
    ros_environment(base=base, domain_id=5)
    assert base == {'ROS_DOMAIN_ID': '3'}


@pytest.mark.parametrize('domain_id', [0, -1, 102, 'x'])
def test_ros_environment_rejects_bad_domain_id(domain_id):
    with pytest.raises(ValueError, match='ROS_DOMAIN_ID'):
        ros_environment(domain_id=domain_id)


@pytest.mark.parametrize('name, value', [
    ('ROS_AUTOMATIC_DISCOVERY_RANGE', value) for value in
    (None, 'SUBNET', 'SYSTEM_DEFAULT', 'OFF', 'localhost')] + [
    ('ROS_DOMAIN_ID', value) for value in (None, '0', '', '999')])
def test_spawn_refuses_without_localhost_discovery_or_valid_domain_id(tmp_path, name, value):
    env = ros_environment(domain_id=7)
    if value is None:
        del env[name]
    else:
        env[name] = value
    marker = tmp_path / 'started'
    with pytest.raises(RosEnvironmentError, match=name):
        spawn_ros_process(_touch_cmd(marker), env)
    time.sleep(0.2)
    assert not marker.exists(), 'the process was started although refused'


def test_spawn_refuses_implicit_environment():
    with pytest.raises(RosEnvironmentError):
        spawn_ros_process([sys.executable, '-c', 'pass'], None)
    assert issubclass(RosEnvironmentError, RuntimeError)


def test_spawn_rejects_env_given_twice():
    env = ros_environment(domain_id=7)
    with pytest.raises(TypeError):
        spawn_ros_process([sys.executable, '-c', 'pass'], env, env=env)


def test_spawn_starts_process_with_hygienic_environment():
    env = ros_environment(domain_id=23)
    proc = spawn_ros_process([sys.executable, '-c', PRINT_ENV], env,
                             stdout=subprocess.PIPE, text=True)
    out, _ = proc.communicate(timeout=PROCESS_TIMEOUT)
    assert proc.returncode == 0
    assert json.loads(out) == {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
                               'ROS_DOMAIN_ID': '23'}


def test_conftest_set_hygienic_environment_for_this_run():
    assert os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    assert 1 <= int(os.environ['ROS_DOMAIN_ID']) <= 101
    launcher.check_ros_environment(os.environ)


# Receives one datagram on the group and prints it; says 'ready' once it has joined.
_MCAST_RECV = textwrap.dedent('''
    import socket, struct, sys
    group, port = sys.argv[1], int(sys.argv[2])
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind(('', port))
    mreq = struct.pack('4s4s', socket.inet_aton(group), socket.inet_aton('0.0.0.0'))
    s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
    s.settimeout(20)
    print('ready', flush=True)
    data, addr = s.recvfrom(1024)
    print(data.decode(), flush=True)
''')
# Sends one datagram to the group (route lookup picks lo, the only device).
_MCAST_SEND = textwrap.dedent('''
    import socket, sys
    group, port = sys.argv[1], int(sys.argv[2])
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
    s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
    s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
    s.sendto(b'hello-from-netns', (group, port))
''')


@pytest.mark.netns
def test_netns_has_only_loopback_with_multicast(netns):
    out = netns.run(['ip', '-o', 'link', 'show'], capture_output=True, text=True,
                    timeout=PROCESS_TIMEOUT, check=True).stdout
    links = [line.split(':')[1].strip() for line in out.splitlines() if line.strip()]
    assert links == ['lo']
    assert 'UP' in out and 'MULTICAST' in out
    routes = netns.run(['ip', 'route', 'show'], capture_output=True, text=True,
                       timeout=PROCESS_TIMEOUT, check=True).stdout
    assert '224.0.0.0/4 dev lo' in routes
    assert netns.inode != launcher._net_namespace_inode()


@pytest.mark.netns
def test_netns_has_no_shared_memory_and_ros_talks_over_udp(netns):
    """Nothing of a killed process can stay in /dev/shm: Fast DDS can map none inside."""
    inside = netns.run(['sh', '-c', 'ls -A /dev/shm; touch /dev/shm/x 2>&1; echo rc=$?'],
                       capture_output=True, text=True, timeout=PROCESS_TIMEOUT)
    assert inside.stdout.split()[-1] == 'rc=1' and 'Read-only' in inside.stdout
    assert inside.stdout.split()[0].startswith('touch:')      # nothing listed: empty
    env = ros_environment(domain_id=launcher.default_domain_id() % 100 + 1)
    procs = [spawn_ros_process([sys.executable, '-c', _SHM_PROBE, name], env, netns=netns,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for name in ('a', 'b')]
    results = [proc.communicate(timeout=PROCESS_TIMEOUT) for proc in procs]
    assert [proc.returncode for proc in procs] == [0, 0], results
    for out, err in results:
        result = json.loads(out.splitlines()[-1])
        assert result['heard'] >= 3, 'the two processes did not hear each other: %r' % results
        assert result['shm'] == [], result
        assert 'Unable to Register SHM Transport' in out + err  # Fast DDS says so, then UDP


# Publishes on 'shm_probe' until it hears its partner there, then prints the shared-memory
# files it has mapped (Fast DDS's would be /dev/shm/fastrtps_*) as JSON.
_SHM_PROBE = textwrap.dedent('''
    import json, sys, time
    import rclpy
    from std_msgs.msg import String
    rclpy.init()
    node = rclpy.create_node('shm_probe_' + sys.argv[1])
    heard, partner = [], [0]

    def on_message(m):
        name, count = m.data.split()
        if name != sys.argv[1]:
            heard.append(name)
            partner[0] = max(partner[0], int(count))
    node.create_subscription(String, 'shm_probe', on_message, 10)
    pub = node.create_publisher(String, 'shm_probe', 10)
    # Talk until both have heard the other 3 times (each message says how often its sender
    # heard): one that stopped once it had heard enough left a partner that discovered it
    # later hearing nothing.
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline and (len(heard) < 3 or partner[0] < 3):
        pub.publish(String(data='%s %d' % (sys.argv[1], len(heard))))
        rclpy.spin_once(node, timeout_sec=0.05)
    for _ in range(5):    # the last counts still on their way
        pub.publish(String(data='%s %d' % (sys.argv[1], len(heard))))
        rclpy.spin_once(node, timeout_sec=0.05)
    with open('/proc/self/maps') as maps:
        shm = sorted({line.split()[-1] for line in maps if '/dev/shm/' in line})
    print(json.dumps({'heard': len(heard), 'shm': shm}), flush=True)
''')


@pytest.mark.netns
def test_netns_processes_start_in_the_callers_working_directory(netns, tmp_path):
    assert netns.run(['pwd'], capture_output=True, text=True, timeout=PROCESS_TIMEOUT,
                     check=True).stdout.strip() == os.getcwd()
    proc = netns.popen(['pwd'], cwd=str(tmp_path), stdout=subprocess.PIPE, text=True)
    assert proc.communicate(timeout=PROCESS_TIMEOUT)[0].strip() == str(tmp_path)


@pytest.mark.netns
def test_netns_multicast_between_two_processes(netns):
    receiver = netns.popen([sys.executable, '-c', _MCAST_RECV, MCAST_GROUP, str(MCAST_PORT)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert receiver.stdout.readline().strip() == 'ready', receiver.stderr.read()
    sender = netns.run([sys.executable, '-c', _MCAST_SEND, MCAST_GROUP, str(MCAST_PORT)],
                       capture_output=True, text=True, timeout=PROCESS_TIMEOUT)
    assert sender.returncode == 0, sender.stderr
    out, err = receiver.communicate(timeout=PROCESS_TIMEOUT)
    assert receiver.returncode == 0, err
    assert out.strip() == 'hello-from-netns'


@pytest.mark.netns
def test_netns_python_can_udp_multicast(netns):
    """Two processes exchange a CAN frame over python-can udp_multicast in the namespace."""
    peer = textwrap.dedent('''
        import sys, can
        from can.interfaces.udp_multicast import UdpMulticastBus
        role = sys.argv[1]
        group = UdpMulticastBus.DEFAULT_GROUP_IPv4
        with can.Bus(interface='udp_multicast', channel=group) as bus:
            if role == 'recv':
                print('ready', flush=True)
                msg = bus.recv(timeout=20)
                print(hex(msg.arbitration_id), bytes(msg.data).hex(), flush=True)
            else:
                bus.send(can.Message(arbitration_id=0x123, data=[1, 2, 3],
                                     is_extended_id=False))
    ''')
    receiver = netns.popen([sys.executable, '-c', peer, 'recv'], stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    assert receiver.stdout.readline().strip() == 'ready', receiver.stderr.read()
    sender = netns.run([sys.executable, '-c', peer, 'send'], capture_output=True, text=True,
                       timeout=PROCESS_TIMEOUT)
    assert sender.returncode == 0, sender.stderr
    out, err = receiver.communicate(timeout=PROCESS_TIMEOUT)
    assert receiver.returncode == 0, err
    assert out.split() == ['0x123', '010203']


@pytest.mark.netns
def test_netns_ros_process_runs_inside(netns):
    env = ros_environment(domain_id=31)
    proc = spawn_ros_process(['ip', '-o', 'link', 'show'], env, netns=netns,
                             stdout=subprocess.PIPE, text=True)
    out, _ = proc.communicate(timeout=PROCESS_TIMEOUT)
    assert proc.returncode == 0
    assert [line.split(':')[1].strip() for line in out.splitlines()] == ['lo']
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'SUBNET'
    with pytest.raises(RosEnvironmentError):
        spawn_ros_process(['true'], env, netns=netns)


@pytest.mark.netns
def test_netns_teardown_leaves_no_process():
    reason = NetNamespace.unavailable_reason()
    if reason is not None:
        pytest.skip('cannot make a private network namespace: %s' % reason)
    ns = NetNamespace()
    with ns:
        inode = ns.inode
        holder = ns.holder_pid
        child = ns.popen(['sleep', '1000'])
        # A grandchild in a session of its own escapes the child's process group: the
        # namespace scan must still find and kill it.
        ns.popen(['sh', '-c', 'setsid sleep 1001 & wait'])
        # A process that ignores SIGTERM is killed after the grace period.
        stubborn = ns.popen([sys.executable, '-c',
                             'import signal, time; signal.signal(signal.SIGTERM, '
                             'signal.SIG_IGN); print("ok", flush=True); time.sleep(1000)'],
                            stdout=subprocess.PIPE, text=True)
        assert stubborn.stdout.readline().strip() == 'ok'
        deadline = time.monotonic() + 5.0
        while len(ns.processes()) < 5 and time.monotonic() < deadline:
            time.sleep(0.05)
        in_ns = ns.processes()
        assert holder in in_ns and child.pid in in_ns and stubborn.pid in in_ns
        assert len(in_ns) >= 5  # holder, sleep, sh, setsid'd sleep, python
    assert not ns.is_open
    assert child.returncode is not None and stubborn.returncode is not None
    assert launcher._wait_gone(in_ns, 5.0) == set()
    assert launcher.pids_in_net_namespace(inode) == []
    ns.close()  # safe to call twice
    with pytest.raises(RuntimeError):
        ns.popen(['true'])


def test_netns_rejects_bad_timeout():
    with pytest.raises(ValueError, match='start_timeout'):
        NetNamespace(start_timeout=0)


def test_leaked_virtual_channel_fails_the_test(pytester):
    """The autouse fixture of conftest.py fails a test that leaves a virtual bus open."""
    with open(os.path.join(os.path.dirname(__file__), 'conftest.py')) as conftest:
        pytester.makeconftest(conftest.read())
    # The leaked bus stays referenced (an unreferenced one is shut down by its __del__).
    pytester.makepyfile(test_leak='''
        import can

        KEPT = []

        def test_closes():
            with can.Bus(interface='virtual', channel='closed_channel'):
                pass

        def test_leaks():
            KEPT.append(can.Bus(interface='virtual', channel='leaked_channel'))

        def test_after_leak():
            pass
    ''')
    result = pytester.runpytest_subprocess('-p', 'no:cacheprovider')
    result.assert_outcomes(passed=3, errors=1)
    result.stdout.fnmatch_lines(['*1 unclosed python-can virtual channel(s): leaked_channel*'])


@pytest.mark.vcan
def test_vcan_round_trip(vcan):
    """On a box with vcan0 up, a frame sent on one socketcan bus reaches another."""
    import can
    with can.Bus(interface='socketcan', channel=vcan) as rx, \
            can.Bus(interface='socketcan', channel=vcan) as tx:
        tx.send(can.Message(arbitration_id=0x7A1, data=b'\x01\x02', is_extended_id=False))
        msg = rx.recv(timeout=2.0)
    assert msg is not None and msg.arbitration_id == 0x7A1 and bytes(msg.data) == b'\x01\x02'


#: Starts the valve emulator as the project starts it, prints its pid, sleeps.
_MIDDLE = textwrap.dedent('''
    import sys, time
    from poppet_valve_ros.launcher import ros_environment, spawn_ros_process
    child = spawn_ros_process(
        [sys.executable, '-m', 'poppet_valve_ros.firmware.valve_sim', '--interface',
         'virtual', '--channel', 'orphan_test', '--rate', '100'], ros_environment(),
        start_new_session=True, stderr=open(sys.argv[1], 'w'))
    print(child.pid, flush=True)
    time.sleep(600)
''')


def _gone(pid):
    """Return True when ``pid`` exited (no process, or a zombie its new parent keeps)."""
    try:
        with open(f'/proc/{pid}/stat') as stream:
            return stream.read().rsplit(')', 1)[1].split()[0] in ('Z', 'X')
    except FileNotFoundError:
        return True


def _kill_and_expect_gone(parent, pid, what):
    """SIGKILL ``parent``; assert ``pid`` ends within PROCESS_TIMEOUT (else kill it)."""
    try:
        parent.kill()
        parent.wait()
        deadline = time.monotonic() + PROCESS_TIMEOUT
        while not _gone(pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert _gone(pid), what
    finally:
        if not _gone(pid):
            os.kill(pid, 9)


def test_a_spawned_program_ends_when_its_parent_is_killed(tmp_path):
    """SIGKILL leaves a parent no chance to stop its children: they watch it themselves."""
    log = tmp_path / 'valve_sim.log'
    middle = subprocess.Popen([sys.executable, '-c', _MIDDLE, str(log)],
                              stdout=subprocess.PIPE, text=True, env=ros_environment())
    child = int(middle.stdout.readline())
    try:
        deadline = time.monotonic() + PROCESS_TIMEOUT
        while 'valve_sim' not in log.read_text() and time.monotonic() < deadline:
            time.sleep(0.05)            # it runs (its status line), watching its parent
        assert not _gone(child), log.read_text()
    finally:
        _kill_and_expect_gone(middle, child, 'the emulator outlived the process that started it')
    print('\n' + log.read_text().strip().splitlines()[-1])


#: Opens a private network namespace, prints its holder's pid, sleeps.
_NAMESPACE_OPENER = textwrap.dedent('''
    import time
    from poppet_valve_ros.launcher import NetNamespace
    namespace = NetNamespace().open()
    print(namespace.holder_pid, flush=True)
    time.sleep(600)
''')


@pytest.mark.netns
def test_a_namespace_holder_ends_when_its_opener_is_killed():
    """A test run killed by its timeout closes no namespace: its holder must not stay."""
    reason = NetNamespace.unavailable_reason()
    if reason is not None:
        pytest.skip('cannot make a private network namespace: %s' % reason)
    opener = subprocess.Popen([sys.executable, '-c', _NAMESPACE_OPENER],
                              stdout=subprocess.PIPE, text=True)
    holder = int(opener.stdout.readline())
    try:
        assert not _gone(holder)
    finally:
        _kill_and_expect_gone(opener, holder,
                              'the namespace holder outlived the process that opened it')


def test_a_program_not_started_by_the_project_watches_nothing(monkeypatch):
    monkeypatch.delenv(launcher.PARENT_PID_VAR, raising=False)
    assert launcher.watch_parent() is None
    monkeypatch.setenv(launcher.PARENT_PID_VAR, 'not a pid')
    assert launcher.watch_parent() is None
    assert launcher.PARENT_PID_VAR not in os.environ      # its children watch their own

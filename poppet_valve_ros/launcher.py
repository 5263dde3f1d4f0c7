"""
Process launcher of the project: ROS network hygiene and private network namespaces.

Every ROS process the project starts (tests, demos, CI, the ``experiment`` command) goes
through :func:`spawn_ros_process`, which refuses to start a process whose environment lets
Fast DDS discover peers beyond this host (``ROS_AUTOMATIC_DISCOVERY_RANGE`` other than
``LOCALHOST``) or shares the default domain (no ``ROS_DOMAIN_ID``).

python-can's ``udp_multicast`` interface sends to a multicast group on the default
interface. :class:`NetNamespace` makes a private network namespace that holds only the
loopback device, with multicast enabled and the route ``224.0.0.0/4 dev lo``, so that such
traffic never leaves the namespace.

A process started by :func:`spawn_ros_process` ends with its parent: it calls
:func:`watch_parent` at start, which sends it SIGTERM when the process that started it is
gone (killed with SIGKILL, say, with no chance to stop its children), so that no node,
emulator or recorder of the project outlives the run that started it.

:class:`NetNamespace` is product code, not a development tool: the ``experiment`` command
over ``udp_multicast`` re-executes itself inside one
(:mod:`poppet_valve_ros.experiment.ros_main`), so it stays here beside
:func:`spawn_ros_process`; tests and benchmarks use the same class. The development tools
proper live in :mod:`poppet_valve_ros.testing`, which no node imports.

Examples
--------
>>> env = ros_environment(domain_id=42)
>>> env['ROS_AUTOMATIC_DISCOVERY_RANGE'], env['ROS_DOMAIN_ID']
('LOCALHOST', '42')
>>> with NetNamespace() as ns:  # doctest: +SKIP
...     proc = ns.popen(['python3', '-m', 'my_multicast_peer'])

"""

import os
import shutil
import signal
import subprocess
import time

#: Environment variable that bounds Fast DDS discovery (ROS 2 Iron and later).
DISCOVERY_RANGE_VAR = 'ROS_AUTOMATIC_DISCOVERY_RANGE'
#: The only discovery range the project accepts: peers on this host only.
LOCALHOST = 'LOCALHOST'
#: Environment variable of the DDS domain.
DOMAIN_ID_VAR = 'ROS_DOMAIN_ID'
#: Smallest and largest domain id accepted. 0 is the default domain that every
#: unconfigured ROS process on the host joins; 101 is the largest id whose ports stay
#: clear of the Linux ephemeral port range (ROS 2 "The ROS_DOMAIN_ID" concept page).
DOMAIN_ID_MIN = 1
DOMAIN_ID_MAX = 101
#: Number of domain ids :func:`default_domain_id` draws from (1..100).
_DOMAIN_ID_SPAN = 100

#: Environment variable that hands a child the pid of the process that started it
#: (:func:`spawn_ros_process`, :func:`watch_parent`).
PARENT_PID_VAR = 'POPPET_VALVE_PARENT_PID'
#: How often a child checks that its parent lives [s].
PARENT_WATCH_PERIOD = 0.5

#: Time to wait for a namespace holder to enter its namespace [s].
NAMESPACE_START_TIMEOUT = 5.0
#: Time a process gets to exit after SIGTERM before it is sent SIGKILL [s].
TERMINATE_TIMEOUT = 2.0
#: Polling period while waiting for processes [s].
_POLL_PERIOD = 0.01
#: IPv4 multicast block routed to the loopback device inside a namespace.
MULTICAST_ROUTE = '224.0.0.0/4'
#: What the namespace holder runs inside its new network and mount namespaces: an empty,
#: read-only tmpfs on /dev/shm (see :class:`NetNamespace`), then sleep until it is killed.
_HOLDER_SCRIPT = ('mount -t tmpfs -o ro,size=4k,mode=755 poppet_valve_no_shm /dev/shm '
                  '&& exec %ssleep infinity')
#: The holder's sleep ends with the process that opened the namespace (a test run killed by
#: its timeout left it behind): util-linux's setpriv sets the parent-death signal, if here.
_PARENT_DEATH = 'setpriv --pdeathsig KILL -- '


class RosEnvironmentError(RuntimeError):
    """
    A ROS process was to be started with an environment that breaks network hygiene.

    Raised by :func:`spawn_ros_process` and :func:`check_ros_environment` when the
    environment lacks ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` or a valid
    ``ROS_DOMAIN_ID``.
    """


class NetNamespaceError(RuntimeError):
    """A private network namespace could not be made or configured."""


def default_domain_id(pid=None):
    """
    Return a domain id for this run, derived from a process id.

    Parameters
    ----------
    pid : int, optional
        Process id to derive the domain id from; ``None`` uses the current process.

    Returns
    -------
    int within [1, 100]
        ``pid % 100 + 1``: concurrent runs on one host most likely get different domains.

    """
    pid = os.getpid() if pid is None else pid
    return pid % _DOMAIN_ID_SPAN + 1


def _validate_domain_id(value):
    """
    Return a domain id as an int, or raise if it is outside the accepted range.

    Parameters
    ----------
    value : int or str
        Candidate domain id.

    Returns
    -------
    int within [1, 101]
        The domain id.

    Raises
    ------
    ValueError
        If `value` is not an integer in [DOMAIN_ID_MIN, DOMAIN_ID_MAX].

    """
    try:
        domain_id = int(str(value).strip())
    except ValueError:
        raise ValueError('ROS_DOMAIN_ID must be an integer in [%d, %d], got %r'
                         % (DOMAIN_ID_MIN, DOMAIN_ID_MAX, value)) from None
    if not DOMAIN_ID_MIN <= domain_id <= DOMAIN_ID_MAX:
        raise ValueError('ROS_DOMAIN_ID must be in [%d, %d], got %d'
                         % (DOMAIN_ID_MIN, DOMAIN_ID_MAX, domain_id))
    return domain_id


def ros_environment(base=None, domain_id=None):
    """
    Return a process environment with localhost-only discovery and a domain id.

    Parameters
    ----------
    base : mapping of str to str, optional
        Environment to start from; ``None`` copies ``os.environ``. It is not modified.
    domain_id : int within [1, 101], optional
        DDS domain id. ``None`` keeps a valid ``ROS_DOMAIN_ID`` of `base` and otherwise
        uses :func:`default_domain_id`.

    Returns
    -------
    dict of str to str
        A copy of `base` with ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and
        ``ROS_DOMAIN_ID`` set.

    Raises
    ------
    ValueError
        If `domain_id` is given and is outside [1, 101].

    """
    env = dict(os.environ if base is None else base)
    if domain_id is None:
        try:
            domain_id = _validate_domain_id(env.get(DOMAIN_ID_VAR, ''))
        except ValueError:
            domain_id = default_domain_id()
    else:
        domain_id = _validate_domain_id(domain_id)
    env[DISCOVERY_RANGE_VAR] = LOCALHOST
    env[DOMAIN_ID_VAR] = str(domain_id)
    return env


def check_ros_environment(env):
    """
    Check that an environment keeps ROS discovery on this host, in its own domain.

    Parameters
    ----------
    env : mapping of str to str
        Environment of the process to be started.

    Raises
    ------
    RosEnvironmentError
        If ``ROS_AUTOMATIC_DISCOVERY_RANGE`` is not ``LOCALHOST`` or ``ROS_DOMAIN_ID`` is
        missing or outside [1, 101].

    """
    if env is None:
        raise RosEnvironmentError(
            'refusing to start a ROS process without an explicit environment: '
            'pass env=ros_environment()')
    discovery = env.get(DISCOVERY_RANGE_VAR)
    if discovery != LOCALHOST:
        raise RosEnvironmentError(
            'refusing to start a ROS process with %s=%r: Fast DDS would discover peers '
            'beyond this host; set %s=%s (see ros_environment())'
            % (DISCOVERY_RANGE_VAR, discovery, DISCOVERY_RANGE_VAR, LOCALHOST))
    if DOMAIN_ID_VAR not in env:
        raise RosEnvironmentError(
            'refusing to start a ROS process without %s: it would join the default '
            'domain 0 shared by every unconfigured ROS process (see ros_environment())'
            % DOMAIN_ID_VAR)
    try:
        _validate_domain_id(env[DOMAIN_ID_VAR])
    except ValueError as err:
        raise RosEnvironmentError('refusing to start a ROS process: %s' % err) from None


def spawn_ros_process(cmd, env, netns=None, **popen_kwargs):
    """
    Start a ROS process, refusing environments that break network hygiene.

    The process gets this process's pid in ``POPPET_VALVE_PARENT_PID``: the project's
    programs end when it is gone (:func:`watch_parent`).

    Parameters
    ----------
    cmd : sequence of str
        Command line of the process.
    env : mapping of str to str
        Its whole environment, e.g. from :func:`ros_environment`; it must hold
        ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a ``ROS_DOMAIN_ID``.
    netns : NetNamespace, optional
        Open namespace to run the process in; ``None`` runs it in the current one.
    **popen_kwargs
        Further keyword arguments of :class:`subprocess.Popen` (not ``env``).

    Returns
    -------
    subprocess.Popen
        The started process.

    Raises
    ------
    RosEnvironmentError
        If `env` fails :func:`check_ros_environment`; no process is started then.
    TypeError
        If `popen_kwargs` holds ``env``.

    """
    if 'env' in popen_kwargs:
        raise TypeError("spawn_ros_process() got 'env' twice")
    check_ros_environment(env)
    env = dict(env, **{PARENT_PID_VAR: str(os.getpid())})
    if netns is not None:
        return netns.popen(cmd, env=env, **popen_kwargs)
    return subprocess.Popen(list(cmd), env=env, **popen_kwargs)


def watch_parent(period_s=PARENT_WATCH_PERIOD):
    """
    End this process (SIGTERM to itself) when the process that spawned it is gone.

    For a process started by :func:`spawn_ros_process` (``POPPET_VALVE_PARENT_PID`` set;
    the variable is removed, so that its own children watch their own parent): a daemon
    thread compares the parent pid with it every ``period_s`` [s]; an orphan is adopted
    by init or a subreaper, and its parent pid changes. Started any other way (``ros2
    run``, a launch file), nothing happens.

    Returns
    -------
    threading.Thread or None
        The watching thread, or None when there is no parent to watch.

    """
    import threading
    value = os.environ.pop(PARENT_PID_VAR, None)
    try:
        parent = int(value) if value else None
    except ValueError:
        parent = None
    if parent is None or parent <= 1:
        return None

    def watch():
        while os.getppid() == parent:
            time.sleep(period_s)
        os.kill(os.getpid(), signal.SIGTERM)

    thread = threading.Thread(target=watch, name='parent-watch', daemon=True)
    thread.start()
    return thread


def _is_sleeping(pid):
    """
    Tell whether a namespace holder has exec'd its final ``sleep``.

    Parameters
    ----------
    pid : int
        Process id of the holder.

    Returns
    -------
    bool
        ``True`` once ``/proc/<pid>/comm`` reads ``sleep``.

    """
    try:
        with open('/proc/%d/comm' % pid) as comm:
            return comm.read().strip() == 'sleep'
    except OSError:
        return False


def _net_namespace_inode(pid='self'):
    """
    Return the identity of the network namespace of a process.

    Parameters
    ----------
    pid : int or str
        Process id, or ``'self'``.

    Returns
    -------
    str or None
        Target of ``/proc/<pid>/ns/net`` (e.g. ``'net:[4026531840]'``), ``None`` if the
        process is gone or not readable.

    """
    try:
        return os.readlink('/proc/%s/ns/net' % pid)
    except OSError:
        return None


def pids_in_net_namespace(inode):
    """
    List the processes of a network namespace.

    Parameters
    ----------
    inode : str
        Identity of the namespace, the target of ``/proc/<pid>/ns/net``, e.g.
        ``'net:[4026532301]'`` (see :attr:`NetNamespace.inode`).

    Returns
    -------
    list of int
        Sorted ids of the processes (zombies excluded) in that namespace.

    """
    pids = []
    for entry in os.listdir('/proc'):
        if entry.isdigit() and _net_namespace_inode(entry) == inode:
            pids.append(int(entry))
    return sorted(pids)


def _wait_gone(pids, timeout):
    """
    Wait until none of some processes is alive.

    Parameters
    ----------
    pids : iterable of int
        Process ids (need not be children of this process).
    timeout : float
        Time to wait at most [s].

    Returns
    -------
    set of int
        The process ids still alive after `timeout`.

    """
    alive = set(pids)
    deadline = time.monotonic() + timeout
    while alive:
        for pid in list(alive):
            try:
                with open('/proc/%d/stat' % pid) as stat:
                    # A zombie has finished; its parent reaps it.
                    if stat.read().rsplit(')', 1)[1].split()[0] == 'Z':
                        alive.discard(pid)
            except OSError:
                alive.discard(pid)
        if not alive or time.monotonic() >= deadline:
            break
        time.sleep(_POLL_PERIOD)
    return alive


class NetNamespace:
    """
    A private network namespace holding only loopback, with multicast on it.

    The namespace is held by ``unshare -n -m -- sleep infinity`` (its sleep ends with the
    process that opened it, where util-linux's ``setpriv`` is); processes enter it with
    ``nsenter -t <holder pid> -n -m``. Inside, ``lo`` is up with multicast on and
    ``224.0.0.0/4`` is routed to it, so IPv4 multicast (python-can ``udp_multicast``)
    works between processes of the namespace and reaches nothing else. Making one needs
    root (``CAP_SYS_ADMIN``) and the ``unshare``, ``nsenter`` and ``ip`` tools.

    The namespace also has a ``/dev/shm`` of its own, an empty read-only tmpfs (in a private
    mount namespace), so that ROS 2 inside runs Fast DDS on UDP over loopback alone.
    rmw_fastrtps adds Fast DDS's shared-memory transport whenever discovery is
    ``LOCALHOST`` (it sets the transports itself: ``FASTDDS_BUILTIN_TRANSPORTS`` and XML
    profiles do not remove it); that transport cannot open its ports there, says so once per
    process (``RTPS_TRANSPORT_SHM Error ... Unable to Register SHM Transport``) and leaves
    the traffic to UDP. Why: a process that is killed leaves its port segments in
    ``/dev/shm`` behind, and a participant started later in the same domain can open such a
    half-made segment and spin in ``rcl_node_init`` for ever (a hung test, py-spy:
    ``SharedMemGlobal::open_port_internal`` in boost's ``spin_wait``); and with the
    transport, stacks of several processes on this 2-core machine lost samples and stalled
    (a subscriber that stopped receiving for tens of seconds) where on UDP they did not.
    Processes outside the namespace are not ROS peers of those inside (neither UDP nor
    shared memory reaches across).

    Use it as a context manager; :meth:`close` kills every process in the namespace and
    the holder, and is safe to call twice.

    Parameters
    ----------
    start_timeout : float, optional
        Time to wait for the holder to enter its new namespace [s].

    Attributes
    ----------
    holder_pid : int or None
        Process id of the holder while the namespace is open.
    inode : str or None
        Identity of the namespace (target of ``/proc/<pid>/ns/net``) while open.

    Examples
    --------
    >>> with NetNamespace() as ns:  # doctest: +SKIP
    ...     ns.run(['ip', 'link', 'show'], capture_output=True, text=True).stdout

    """

    _TOOLS = ('unshare', 'nsenter', 'ip')

    def __init__(self, start_timeout=NAMESPACE_START_TIMEOUT):
        if not start_timeout > 0:
            raise ValueError('start_timeout must be > 0 s, got %r' % (start_timeout,))
        self._start_timeout = float(start_timeout)
        self._holder = None
        self._children = []
        self.holder_pid = None
        self.inode = None

    @classmethod
    def unavailable_reason(cls):
        """
        Probe whether namespaces can be made here.

        Makes and drops a throw-away namespace (``unshare -n -m -- true``).

        Returns
        -------
        str or None
            Why a namespace cannot be made, or ``None`` if it can.

        """
        missing = [tool for tool in cls._TOOLS if shutil.which(tool) is None]
        if missing:
            return 'tools not found on PATH: %s' % ', '.join(missing)
        try:
            probe = subprocess.run(['unshare', '-n', '-m', '--', 'true'],
                                   capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.TimeoutExpired) as err:
            return 'unshare -n -m failed: %s' % err
        if probe.returncode != 0:
            return ('unshare -n -m failed (needs root / CAP_SYS_ADMIN): %s'
                    % probe.stderr.strip())
        return None

    @classmethod
    def is_available(cls):
        """
        Tell whether a private network namespace can be made here.

        Returns
        -------
        bool
            ``True`` if :meth:`unavailable_reason` finds no obstacle.

        """
        return cls.unavailable_reason() is None

    @property
    def is_open(self):
        """bool: ``True`` between a successful :meth:`open` and :meth:`close`."""
        return self._holder is not None

    def open(self):
        """
        Make the namespace and configure its loopback device.

        Returns
        -------
        NetNamespace
            This namespace.

        Raises
        ------
        NetNamespaceError
            If the namespace cannot be made or configured; nothing is left behind.
        RuntimeError
            If it is already open.

        """
        if self.is_open:
            raise RuntimeError('namespace is already open')
        outer = _net_namespace_inode()
        try:
            self._holder = subprocess.Popen(
                ['unshare', '-n', '-m', '--propagation', 'private', '--', 'sh', '-c',
                 _HOLDER_SCRIPT % (_PARENT_DEATH if shutil.which('setpriv') else '')],
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
        except OSError as err:
            raise NetNamespaceError('cannot start unshare: %s' % err) from err
        self.holder_pid = self._holder.pid
        deadline = time.monotonic() + self._start_timeout
        try:
            # The holder mounts its /dev/shm, then execs sleep: wait for both.
            while True:
                inode = _net_namespace_inode(self.holder_pid)
                if inode is not None and inode != outer and _is_sleeping(self.holder_pid):
                    self.inode = inode
                    break
                if self._holder.poll() is not None:
                    raise NetNamespaceError('unshare -n -m exited with %d: %s' % (
                        self._holder.returncode, self._holder.stderr.read().decode().strip()))
                if time.monotonic() >= deadline:
                    raise NetNamespaceError('unshare -n -m did not make a namespace within '
                                            '%g s' % self._start_timeout)
                time.sleep(_POLL_PERIOD)
            for args in (['link', 'set', 'lo', 'up'],
                         ['link', 'set', 'lo', 'multicast', 'on'],
                         ['route', 'add', MULTICAST_ROUTE, 'dev', 'lo']):
                result = self.run(['ip'] + args, capture_output=True, text=True, timeout=10)
                if result.returncode != 0:
                    raise NetNamespaceError('ip %s failed in the namespace: %s'
                                            % (' '.join(args), result.stderr.strip()))
        except BaseException:
            self.close()
            raise
        return self

    def __enter__(self):
        """Open the namespace; see :meth:`open`."""
        return self.open()

    def __exit__(self, exc_type, exc, tb):
        """Close the namespace; see :meth:`close`."""
        self.close()

    def command(self, cmd, cwd=None):
        """
        Return a command line that runs `cmd` inside the namespace.

        Parameters
        ----------
        cmd : sequence of str
            Command line.
        cwd : str, optional
            Working directory of `cmd`; ``None`` is this process's. (Entering a mount
            namespace, nsenter would otherwise start it in ``/``.)

        Returns
        -------
        list of str
            ``['nsenter', '-t', <holder pid>, '-n', '-m', '--wd=<cwd>', '--', *cmd]``.

        Raises
        ------
        RuntimeError
            If the namespace is not open.

        """
        if not self.is_open:
            raise RuntimeError('namespace is not open')
        wd = os.path.abspath(os.getcwd() if cwd is None else cwd)
        return ['nsenter', '-t', str(self.holder_pid), '-n', '-m', '--wd=' + wd,
                '--'] + list(cmd)

    def popen(self, cmd, env=None, **popen_kwargs):
        """
        Start a process inside the namespace.

        The process gets a session (and process group) of its own, so that :meth:`close`
        can signal it together with its children.

        Parameters
        ----------
        cmd : sequence of str
            Command line.
        env : mapping of str to str, optional
            Its environment; ``None`` inherits this process's.
        **popen_kwargs
            Further keyword arguments of :class:`subprocess.Popen`.

        Returns
        -------
        subprocess.Popen
            The started process (nsenter execs `cmd`, so its pid is the command's).

        Raises
        ------
        RuntimeError
            If the namespace is not open.

        """
        popen_kwargs.setdefault('start_new_session', True)
        proc = subprocess.Popen(self.command(cmd, popen_kwargs.get('cwd')), env=env,
                                **popen_kwargs)
        self._children.append(proc)
        return proc

    def run(self, cmd, env=None, **run_kwargs):
        """
        Run a command inside the namespace and wait for it.

        Parameters
        ----------
        cmd, env
            As for :meth:`popen`.
        **run_kwargs
            Further keyword arguments of :func:`subprocess.run` (e.g. ``timeout`` in s,
            ``capture_output``, ``check``).

        Returns
        -------
        subprocess.CompletedProcess
            The finished command.

        Raises
        ------
        RuntimeError
            If the namespace is not open.
        subprocess.TimeoutExpired
            If ``timeout`` passes first (the command is killed).

        """
        return subprocess.run(self.command(cmd, run_kwargs.get('cwd')), env=env,
                              **run_kwargs)

    def processes(self):
        """
        List the processes inside the namespace, the holder included.

        Returns
        -------
        list of int
            Process ids whose network namespace is this one (empty once closed).

        """
        if self.inode is None:
            return []
        return pids_in_net_namespace(self.inode)

    def close(self, timeout=TERMINATE_TIMEOUT):
        """
        Kill every process in the namespace, then the holder. Safe to call twice.

        Started processes get SIGTERM (to their process group) and, after `timeout`,
        SIGKILL; any other process still in the namespace gets SIGKILL.

        Parameters
        ----------
        timeout : float, optional
            Time a process gets to exit after SIGTERM [s].

        """
        for proc in self._children:
            if proc.poll() is None:
                _signal_group(proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + timeout
        for proc in self._children:
            try:
                proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                _signal_group(proc.pid, signal.SIGKILL)
                proc.wait()
        holder = self.holder_pid
        for pid in self.processes():
            if pid != holder:
                _signal(pid, signal.SIGKILL)
        _wait_gone([pid for pid in self.processes() if pid != holder], timeout)
        if self._holder is not None:
            if self._holder.poll() is None:
                self._holder.kill()
            self._holder.wait()
            if self._holder.stderr is not None:
                self._holder.stderr.close()
        self._children = []
        self._holder = None
        self.holder_pid = None
        self.inode = None

    def __repr__(self):
        """Return a short description with the holder pid."""
        state = 'holder pid %s' % self.holder_pid if self.is_open else 'closed'
        return '<NetNamespace %s>' % state


def _signal(pid, signum):
    """
    Send a signal to a process, ignoring one that is already gone.

    Parameters
    ----------
    pid : int
        Process id.
    signum : int
        Signal number.

    """
    try:
        os.kill(pid, signum)
    except ProcessLookupError:
        pass


def _signal_group(pid, signum):
    """
    Send a signal to the process group led by a process, or to the process alone.

    Parameters
    ----------
    pid : int
        Process id of the group leader.
    signum : int
        Signal number.

    """
    try:
        os.killpg(pid, signum)
    except ProcessLookupError:
        _signal(pid, signum)
    except PermissionError:
        _signal(pid, signum)

"""
The test rig of the tests and benchmarks: waits, service calls, stacks, a lockstep valve.

Imports no rclpy at module level, so ROS-free tests may use it too.

- :func:`wait_for` polls a condition while another thread spins the nodes;
  :func:`spin_until` spins an executor in the calling thread until a condition holds.
- :func:`call_client`, :func:`call_service` and :func:`set_parameters` make one service
  call, either way (``executor=None``: another thread spins; else this thread spins it).
- :class:`InProcessStack`: emulator thread, can_bridge, controller, optionally ilc, and a
  checker node in one process over a python-can bus of its own; its life cycle (spin
  thread, liveness, close) is that of the experiment's
  :class:`~poppet_valve_ros.experiment.stack.EmbeddedStack`.
- :class:`LockstepValve`: an in-process valve node around ``SimulatedValve`` that publishes
  one sample, spins until the command answering it arrives, then steps the valve.
- :func:`offline_trial`, :func:`offline_curve`: the offline bench's figures to compare to.
- :func:`script`, :func:`stop_process`, :func:`read_line`, :func:`run_ros_process`:
  processes of the stack and of the tests.
"""

import os
import select
import signal
import subprocess
import sysconfig
import threading
import time
import uuid
import weakref

from poppet_valve_ros.experiment.stack import EmbeddedStack
from poppet_valve_ros.launcher import ros_environment
from poppet_valve_ros.launcher import spawn_ros_process
from poppet_valve_ros.references import paper_reference

#: Folder of the installed console scripts (valve_sim, can_bridge, controller, ilc).
SCRIPTS = sysconfig.get_path('scripts')
#: Time a process gets to stop after SIGINT/SIGTERM before SIGKILL [s].
STOP_TIMEOUT = 10.0
#: Longest wait of one service call (service discovered, then answered) [s].
CALL_TIMEOUT = 10.0
#: Absolute ambient pressure of the emulator and the controller [Pa].
AMBIENT_PA = 101_325.0
#: The bridge's ``valve_lost_timeout`` [s] of the test stacks (3 s rather than the 0.35 s
#: default), :class:`InProcessStack`'s own. In an in-process stack the emulator is a thread
#: of the test process, so a stall of the process (its garbage collector, or the process
#: descheduled on a loaded 2-core machine) silences the valve's heartbeats with it: a
#: fresh-clone CI run with a study beside it saw 0.585 s without one at the start of a
#: valve-loop test, the loss latched the controller's safe state and no trial ran. The
#: cross-process stacks of the tests use it for the same reason. Tests of heartbeat loss
#: (reliability cases 4 and 6) ask for the bridge's default explicitly.
STALL_LOST_TIMEOUT_S = 3.0
#: Seed of the simulated valve in the stacks of the tests.
SEED = 3
#: Longest wall time a single lockstep answer may take in one process [s].
ANSWER_TIMEOUT = 5.0

#: Service clients made by :func:`call_service`, per node and (type, name): made once.
_CLIENTS = weakref.WeakKeyDictionary()


def wait_for(predicate, timeout=5.0, period=0.005):
    """
    Poll ``predicate`` until it is true or ``timeout`` passed; return its last value.

    Parameters
    ----------
    predicate : callable
        Condition, called without arguments.
    timeout : float, optional
        Longest wait [s].
    period : float, optional
        Sleep between two polls [s].

    Returns
    -------
    object
        The last value of ``predicate()`` (true unless the wait timed out).

    """
    return _poll(predicate, timeout, lambda: time.sleep(period))


def spin_until(executor, predicate, timeout=5.0, period=0.05):
    """
    Spin ``executor`` in this thread until ``predicate`` is true or ``timeout`` passed.

    Parameters
    ----------
    executor : rclpy.executors.Executor
        Executor of the nodes the condition waits on (no other thread spins it).
    predicate, timeout
        As for :func:`wait_for`.
    period : float, optional
        Longest single ``spin_once`` [s].

    Returns
    -------
    object
        As for :func:`wait_for`.

    """
    return _poll(predicate, timeout, lambda: executor.spin_once(timeout_sec=period))


def _poll(predicate, timeout, pause):
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value or time.monotonic() > deadline:
            return value
        pause()


def _wait(predicate, timeout, executor):
    if executor is None:
        return wait_for(predicate, timeout)
    return spin_until(executor, predicate, timeout)


def wait_future(future, timeout=CALL_TIMEOUT, executor=None, what='the call'):
    """
    Wait until ``future`` is done and return its result.

    Parameters
    ----------
    future : rclpy.task.Future
        Future of a service or parameter call.
    timeout : float, optional
        Longest wait [s].
    executor : rclpy.executors.Executor, optional
        Executor to spin here; ``None``: another thread spins the node.
    what : str, optional
        What is waited for, for the error message.

    Returns
    -------
    object
        ``future.result()`` (raises the call's exception, if any).

    Raises
    ------
    TimeoutError
        If the future is not done within ``timeout``.

    """
    if not _wait(future.done, timeout, executor):
        raise TimeoutError('no answer from %s within %g s' % (what, timeout))
    return future.result()


def call_client(client, request, timeout=CALL_TIMEOUT, executor=None):
    """
    Wait for a client's service, call it and return the response.

    Parameters
    ----------
    client : rclpy.client.Client
        Client of the service.
    request : object
        Request message.
    timeout : float, optional
        Longest wait for the service, then again for its answer [s].
    executor : rclpy.executors.Executor, optional
        Executor of the client's node to spin here; ``None``: another thread spins it.

    Returns
    -------
    object
        The response.

    Raises
    ------
    TimeoutError
        If the service is not discovered or does not answer within ``timeout``.

    """
    if not _wait(client.service_is_ready, timeout, executor):
        raise TimeoutError('service %s not available within %g s' % (client.srv_name, timeout))
    return wait_future(client.call_async(request), timeout, executor, client.srv_name)


def call_service(node, srv_type, name, request, timeout=CALL_TIMEOUT, executor=None):
    """
    Call a service of the graph from ``node`` and return the response.

    The client is made at the first call of that service from that node and kept.

    Parameters
    ----------
    node : rclpy.node.Node
        Node that calls.
    srv_type : type
        Service type, e.g. ``std_srvs.srv.SetBool``.
    name : str
        Service name, resolved against the node's namespace.
    request, timeout
        As for :func:`call_client`.
    executor : rclpy.executors.Executor, optional
        Executor of ``node`` to spin here; ``None``: another thread spins it.

    Returns
    -------
    object
        The response; errors as for :func:`call_client`.

    """
    clients = _CLIENTS.setdefault(node, {})
    client = clients.get((srv_type, name))
    if client is None:
        client = clients[(srv_type, name)] = node.create_client(srv_type, name)
    return call_client(client, request, timeout, executor)


def set_parameters(client, parameters, atomically=False, timeout=CALL_TIMEOUT, executor=None):
    """
    Set parameters of another node through its parameter services; return the results.

    Parameters
    ----------
    client : rclpy.parameter_client.AsyncParameterClient
        Parameter client of the node.
    parameters : list of rclpy.parameter.Parameter
        Parameters to set.
    atomically : bool, optional
        Use ``set_parameters_atomically`` (one result) instead of ``set_parameters``.
    timeout, executor
        As for :func:`call_client`, the services of the node in place of one service.

    Returns
    -------
    list of rcl_interfaces.msg.SetParametersResult
        One result per parameter, or the one result of an atomic set; errors as for
        :func:`call_client`.

    """
    what = 'parameters of %s' % client.remote_node_name
    if not _wait(client.services_are_ready, timeout, executor):
        raise TimeoutError('%s not available within %g s' % (what, timeout))
    call = client.set_parameters_atomically if atomically else client.set_parameters
    response = wait_future(call(parameters), timeout, executor, what)
    return [response.result] if atomically else list(response.results)


# -- the offline reference --------------------------------------------------------------

def offline_trial(seed=SEED, dp_pa=0.0, sample_rate_hz=16_000.0):
    """
    Return the RMSE of the first feedback-only trial on the offline bench.

    Parameters
    ----------
    seed : int, optional
        Seed of the simulated valve.
    dp_pa : float, optional
        Supply pressure, gauge [Pa].
    sample_rate_hz : float, optional
        Sample rate [Hz].

    Returns
    -------
    float
        Trial RMSE [mm].

    """
    from poppet_valve_ros.experiment.offline import ExperimentConfig
    from poppet_valve_ros.experiment.offline import OfflineBench
    bench = OfflineBench(ExperimentConfig(seed=seed, sample_rate_hz=sample_rate_hz))
    bench.set_supply(dp_pa)
    return bench.run_trial().rmse_mm


def offline_curve(seed, p_mpa, iterations, sample_rate_hz):
    """
    Return the offline learning curve of one table row, same seed.

    Parameters
    ----------
    seed : int
        Seed of the simulated valve.
    p_mpa : float
        Supply pressure of the row, gauge [MPa].
    iterations : int
        ILC updates.
    sample_rate_hz : float
        Sample rate [Hz].

    Returns
    -------
    list of float
        RMSE per trial [mm].

    """
    from poppet_valve_ros.experiment.offline import ExperimentConfig
    from poppet_valve_ros.experiment.offline import learn_table
    from poppet_valve_ros.experiment.offline import OfflineBench
    config = ExperimentConfig(seed=seed, table_pressures_mpa=(p_mpa,), iterations=iterations,
                              sample_rate_hz=sample_rate_hz)
    _, curves, _ = learn_table(OfflineBench(config), config)
    return list(curves[f'{p_mpa:.3f}'])


# -- processes --------------------------------------------------------------------------

def script(name):
    """Return the path of an installed console script ``name``."""
    return os.path.join(SCRIPTS, name)


def stop_process(proc, sig=signal.SIGINT, timeout=STOP_TIMEOUT):
    """
    Stop a process with ``sig``, SIGKILL after ``timeout``; return its output.

    Parameters
    ----------
    proc : subprocess.Popen
        Process started with text pipes (or none).
    sig : int, optional
        First signal.
    timeout : float, optional
        Time it gets to exit after ``sig`` [s].

    Returns
    -------
    str
        Its stdout and stderr, concatenated.

    """
    if proc.poll() is None:
        proc.send_signal(sig)
    out, err, _ = _communicate(proc, timeout)
    return out + err


def run_ros_process(argv, timeout):
    """
    Run ``argv`` to its end with the ROS network hygiene of the launcher.

    Parameters
    ----------
    argv : list of str
        Command and its arguments.
    timeout : float
        Longest run [s]; then it is killed.

    Returns
    -------
    tuple of (int, str, str)
        Exit status, stdout and stderr.

    Raises
    ------
    TimeoutError
        If it still ran after ``timeout`` (the message carries its output).

    """
    proc = spawn_ros_process(argv, ros_environment(), stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True)
    out, err, killed = _communicate(proc, timeout)
    if killed:
        raise TimeoutError('%s still ran after %g s:\n%s%s' % (argv, timeout, out, err))
    return proc.returncode, out, err


def _communicate(proc, timeout):
    """Return stdout, stderr ('' without a pipe) and whether ``proc`` had to be killed."""
    try:
        out, err = proc.communicate(timeout=timeout)
        killed = False
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        killed = True
    return out or '', err or '', killed


def read_line(proc, prefix, timeout):
    """
    Return the first stdout line of ``proc`` that starts with ``prefix``.

    Parameters
    ----------
    proc : subprocess.Popen
        Process with a text stdout pipe.
    prefix : str
        Start of the line.
    timeout : float
        Longest wait [s].

    Returns
    -------
    str
        The line.

    Raises
    ------
    TimeoutError
        If no such line came within ``timeout`` (or the process ended first).

    """
    deadline = time.monotonic() + timeout
    seen = []
    while time.monotonic() < deadline:
        ready, _, _ = select.select([proc.stdout], [], [], 0.1)
        if not ready:
            if proc.poll() is not None:
                break
            continue
        line = proc.stdout.readline()
        if not line:
            break
        seen.append(line)
        if line.startswith(prefix):
            return line
    raise TimeoutError('no %r line within %g s; got %r' % (prefix, timeout, seen[-20:]))


# -- the in-process stack ---------------------------------------------------------------

class InProcessStack(EmbeddedStack):
    """
    Emulator thread, can_bridge, controller, optionally ilc, and a checker node in one process.

    Over a python-can bus of its own (``virtual`` on a fresh channel unless told), in an
    rclpy context of its own. One executor thread spins every node (SingleThreadedExecutor,
    or the nodes' EventsExecutor with ``events_executor``), one thread runs the emulator.
    Every sample goes emulator -> CAN frame -> bridge -> ``valve/state`` -> controller ->
    ``valve/current_command`` -> bridge -> CAN frame -> emulator, in lockstep unless the
    firmware config says realtime. :meth:`open` starts it (or use it as a context manager);
    :meth:`close` stops everything and is safe to call twice.

    Parameters
    ----------
    rate_hz : float
        Tick rate of emulator, bridge (``tick_rate``) and controller (``sample_rate_hz``)
        [Hz].
    seed : int, optional
        Seed of the emulated valve.
    supply_gauge_pa : float, optional
        Regulator setpoint at boot, gauge [Pa].
    ilc : bool, optional
        Also run the ilc node.
    controller_params, ilc_params, bridge_params : dict of str to object, optional
        Parameter overrides of the nodes (added to the stack's own; the bridge's own are
        the tick rate, ``command_deadline`` 1 s and ``valve_lost_timeout``
        :data:`STALL_LOST_TIMEOUT_S`).
    firmware : bool, optional
        Run the emulator; ``False``: the caller runs firmware on :attr:`channel`.
    firmware_config : dict of str to object, optional
        :class:`~poppet_valve_ros.firmware.emulator.FirmwareConfig` fields over the stack's
        (``rate_hz``, ``seed``, ``initial_supply_pa``, ``watchdog_s`` of 1 s: lockstep waits
        for every command, and a stall of a loaded machine must not trip the valve into
        SAFE, which latches the controller's safe state; ``initial_position_m``).
    interface, channel : str, optional
        python-can interface and channel; ``channel=None`` makes a fresh ``virtual`` one.
    events_executor : bool, optional
        Spin the nodes on an EventsExecutor, as their own mains do.
    checker_setup : callable, optional
        Called with the checker node before the executor starts (its timers, publishers).

    Attributes
    ----------
    bridge, controller, ilc, checker : rclpy.node.Node
        The nodes (``ilc`` None without ``ilc``).
    firmware : ValveFirmware or None
        The emulator.
    rmse_mm : list of float
        RMSE of every ``controller/trial_rmse`` heard [mm].
    supply : float or None
        Newest ``supply/pressure`` heard, absolute [Pa].

    """

    transport = 'in-process test stack (one executor thread, emulator thread)'

    def __init__(self, rate_hz, seed=SEED, supply_gauge_pa=0.0, ilc=False,
                 controller_params=None, ilc_params=None, bridge_params=None, firmware=True,
                 firmware_config=None, interface='virtual', channel=None,
                 events_executor=False, checker_setup=None):
        super().__init__(config=None)
        self.rate_hz = float(rate_hz)
        self.seed, self.supply_gauge_pa, self._with_ilc = seed, supply_gauge_pa, ilc
        self._params = {'controller': dict(controller_params or {}),
                        'ilc': dict(ilc_params or {}), 'bridge': dict(bridge_params or {})}
        self._with_firmware = firmware
        self._firmware_config = dict(firmware_config or {})
        self.interface = interface
        self.channel = channel or 'stack_%s' % uuid.uuid4().hex[:8]
        self._events_executor = events_executor
        self._checker_setup = checker_setup
        self.bridge = self.controller = self.ilc = self.checker = None
        self.rmse_mm, self.supply = [], None

    def open(self):
        """Start the emulator and the nodes; return this stack."""
        import can
        from poppet_valve_ros.firmware.emulator import FirmwareConfig
        from poppet_valve_ros.firmware.emulator import ValveFirmware
        from poppet_valve_ros.nodes._runner import make_executor
        from poppet_valve_ros.nodes.can_bridge import CanBridge
        from poppet_valve_ros.nodes.controller import Controller
        from poppet_valve_ros.nodes.ilc import Ilc
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions
        from sensor_msgs.msg import FluidPressure
        from std_msgs.msg import Float64
        rate = self.rate_hz
        try:
            self.context = ctx = rclpy.Context()
            rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
            if self._with_firmware:
                self.bus = can.Bus(interface=self.interface, channel=self.channel)
                config = dict(rate_hz=rate, seed=self.seed,
                              initial_supply_pa=AMBIENT_PA + self.supply_gauge_pa,
                              watchdog_s=1.0, initial_position_m=paper_reference(rate).start)
                config.update(self._firmware_config)
                self.firmware = ValveFirmware(self.bus, FirmwareConfig(**config))
            bridge = {'can_interface': self.interface, 'can_channel': self.channel,
                      'tick_rate': rate, 'command_deadline': 1.0,   # lockstep: never late
                      'valve_lost_timeout': STALL_LOST_TIMEOUT_S}
            bridge.update(self._params['bridge'])
            self.bridge = CanBridge(context=ctx, parameter_overrides=_overrides(bridge))
            self.nodes.append(self.bridge)
            controller = dict({'sample_rate_hz': rate}, **self._params['controller'])
            self.controller = Controller(context=ctx,
                                         parameter_overrides=_overrides(controller))
            self.nodes.append(self.controller)
            if self._with_ilc:
                self.ilc = Ilc(context=ctx, parameter_overrides=_overrides(self._params['ilc']))
                self.nodes.append(self.ilc)
            self.checker = rclpy.create_node('checker_%s' % uuid.uuid4().hex[:8], context=ctx)
            self.nodes.append(self.checker)
            self.checker.create_subscription(Float64, 'controller/trial_rmse',
                                             lambda m: self.rmse_mm.append(m.data * 1e3), 10)
            self.checker.create_subscription(FluidPressure, 'supply/pressure',
                                             self._on_supply, 10)
            self.setpoint = self.checker.create_publisher(FluidPressure, 'supply/setpoint', 10)
            if self._checker_setup is not None:
                self._checker_setup(self.checker)
            if self._events_executor:
                self.executor = make_executor(context=ctx)
            else:
                self.executor = SingleThreadedExecutor(context=ctx)
            for node in self.nodes:
                self.executor.add_node(node)
            self._threads = [threading.Thread(target=self._spin, args=(self.executor,),
                                              daemon=True, name='executor')]
            if self.firmware is not None:
                self._threads.append(threading.Thread(target=self.firmware.run, daemon=True,
                                                      name='valve_sim'))
            for thread in self._threads:
                thread.start()
        except BaseException:
            self.close()
            raise
        return self

    def _on_supply(self, msg):
        self.supply = msg.fluid_pressure

    def call(self, srv_type, name, request, timeout=CALL_TIMEOUT):
        """Call a service of the graph from the checker node; return the response."""
        return call_service(self.checker, srv_type, name, request, timeout)

    def enable(self, supply_pa=AMBIENT_PA):
        """
        Enable the controller (it enables the valve) and set the supply.

        Parameters
        ----------
        supply_pa : float, optional
            Absolute supply setpoint [Pa]; waited for within 1.5 kPa.

        """
        from sensor_msgs.msg import FluidPressure
        from std_srvs.srv import SetBool
        assert wait_for(self.controller._valve_enable.service_is_ready, CALL_TIMEOUT), \
            'the controller did not discover valve/enable'
        assert self.call(SetBool, 'controller/enable', SetBool.Request(data=True)).success
        worker = self.bridge.worker         # valve-loop mode: a lockstep valve sends
        assert wait_for(lambda: worker.engaged if worker is not None   # nothing till SETTLE
                        else self.bridge.core.last_state is not None
                        and self.bridge.core.last_state.enabled, 10.0), 'valve not enabled'
        self.setpoint.publish(FluidPressure(fluid_pressure=supply_pa))
        assert wait_for(lambda: self.supply is not None and abs(self.supply - supply_pa) < 1_500,
                        20.0), 'supply %r Pa, setpoint %r Pa' % (self.supply, supply_pa)

    def trial(self, timeout=90.0):
        """
        Start one trial over ``controller/start_trial`` and return its RMSE.

        Parameters
        ----------
        timeout : float, optional
            Longest wall time of the trial [s].

        Returns
        -------
        float
            Trial RMSE [mm].

        """
        from std_srvs.srv import Trigger
        n = len(self.rmse_mm)
        assert self.call(Trigger, 'controller/start_trial', Trigger.Request()).success
        assert wait_for(lambda: len(self.rmse_mm) > n, timeout, 0.02), 'no trial finished'
        return self.rmse_mm[-1]


def _overrides(values):
    from rclpy.parameter import Parameter
    return [Parameter(name, value=value) for name, value in values.items()]


# -- the lockstep valve node ------------------------------------------------------------

class LockstepValve:
    """
    In-process valve node: one state sample out, wait for its command, step the simulation.

    A node around ``SimulatedValve`` that stands in for can_bridge + emulator: it publishes
    ``valve/upstream_pressure`` and ``valve/state``, spins the shared executor until the
    ``valve/current_command`` naming that sample's stamp arrives, then steps the valve with
    it, exactly as ``OfflineBench`` steps the loop. Given the in-process controller it also
    waits for each trial's record, so that the sequence (supply settling, trial requests
    between samples) is the offline bench's.

    Parameters
    ----------
    executor : rclpy.executors.Executor
        Executor of this node and the controller, spun by this node's waits only.
    controller : Controller, optional
        The controller node of this process (its trial records are waited for).
    rate_hz : float, optional
        Sample rate [Hz].
    seed : int, optional
        Seed of the simulated valve.
    config : ExperimentConfig, optional
        Supply settling and trial limits; ``None``: the defaults.
    physics : bool, optional
        Step a ``SimulatedValve``; ``False``: publish a fixed sample (a bare round trip).
    name : str, optional
        Node name.
    context : rclpy.context.Context, optional
        Context of the node.

    Attributes
    ----------
    node : rclpy.node.Node
        The node (added to ``executor``).
    records : list of TrialRecord
        Every ``controller/trial`` heard.
    rmse_m : list of float
        Every ``controller/trial_rmse`` heard [m].
    ticks : int
        Samples answered.
    latency_s : float
        Time of the last round trip, sample published to command received [s].

    """

    def __init__(self, executor, controller=None, rate_hz=16_000.0, seed=SEED, config=None,
                 physics=True, name='lockstep_valve', context=None):
        import rclpy
        from poppet_valve_ros.experiment.offline import ExperimentConfig
        from poppet_valve_ros.valve_model.valve import SimulatedValve
        from sensor_msgs.msg import FluidPressure
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64
        from std_msgs.msg import Float64MultiArray
        from std_srvs.srv import SetBool
        from std_srvs.srv import Trigger
        self.executor, self.controller = executor, controller
        self.rate_hz = float(rate_hz)
        self.config = ExperimentConfig() if config is None else config
        self.reference = paper_reference(self.rate_hz)
        node = self.node = rclpy.create_node(name, context=context)
        self._state_pub = node.create_publisher(JointState, 'valve/state', 10)
        self._pressure_pub = node.create_publisher(FluidPressure, 'valve/upstream_pressure', 10)
        node.create_subscription(JointState, 'valve/current_command', self._command_cb, 10)
        node.create_subscription(Float64MultiArray, 'controller/trial', self._trial_cb, 10)
        node.create_subscription(Float64, 'controller/trial_rmse', self._rmse_cb, 10)
        self.start_client = node.create_client(Trigger, 'controller/start_trial')
        self.enable_client = node.create_client(SetBool, 'controller/enable')
        self._types = (JointState, FluidPressure, Trigger)
        self._answer = None
        self.records, self.rmse_m = [], []
        self.ticks, self.latency_s = 0, None
        self.valve = None
        if physics:
            self.valve = SimulatedValve(self.config.params, self.rate_hz, seed=seed)
            self.valve.reset(supply_gauge_pa=0.0, position_m=self.reference.start)
            self._m = self.valve.step(0.0)
        executor.add_node(node)

    def _command_cb(self, msg):
        self._answer = msg

    def _trial_cb(self, msg):
        from poppet_valve_ros.nodes import _messages
        self.records.append(_messages.unpack_trial(msg))

    def _rmse_cb(self, msg):
        self.rmse_m.append(msg.data)

    def spin_until(self, predicate, timeout=ANSWER_TIMEOUT):
        """Spin the shared executor until ``predicate()`` holds (raise TimeoutError)."""
        if not spin_until(self.executor, predicate, timeout):
            raise TimeoutError('no answer within %.1f s' % timeout)

    def call(self, client, request, timeout=ANSWER_TIMEOUT):
        """Call a service through ``client`` and wait for the answer (no tick passes)."""
        return call_client(client, request, timeout, self.executor)

    def call_service(self, srv_type, name, request, timeout=CALL_TIMEOUT):
        """Call a service of the graph by name; return the response."""
        return call_service(self.node, srv_type, name, request, timeout, self.executor)

    def wait_matched(self, timeout=20.0):
        """Wait until the controller's subscription and publisher of the loop are matched."""
        if not spin_until(self.executor, lambda: self._state_pub.get_subscription_count() > 0
                          and self.node.count_publishers('valve/current_command') > 0,
                          timeout):
            raise TimeoutError('controller topics not matched within %g s' % timeout)
        time.sleep(0.5)  # let the remote endpoints finish matching in both directions

    def tick(self):
        """Publish one sample, wait for the command answering it, step the valve."""
        import rclpy
        from poppet_valve_ros.nodes import _messages
        joint_state, fluid_pressure, _ = self._types
        if self.valve is not None:
            m = self._m
            k, position, current, pressure = (m.tick, m.position_m, m.coil_current_a,
                                              m.upstream_pressure_pa)
        else:
            k, position, current, pressure = self.ticks, self.reference.start, 0.0, AMBIENT_PA
        stamp = rclpy.time.Time(
            nanoseconds=1_000_000_000 + round(k * 1e9 / self.rate_hz)).to_msg()
        state = _messages.joint_state(stamp, position, current)
        state.velocity = [m.velocity_m_s if self.valve is not None else 0.0]
        self._answer = None
        started = time.perf_counter()
        self._pressure_pub.publish(fluid_pressure(fluid_pressure=pressure))
        self._state_pub.publish(state)
        self.spin_until(lambda: self._answer is not None
                        and self._answer.header.stamp == stamp)
        self.latency_s = time.perf_counter() - started
        if self.controller is not None:
            from poppet_valve_ros.controllers.control_loop import Phase
            loop = self.controller.loop
            done = loop.trial_id - (1 if loop.phase is Phase.TRIAL else 0)
            if done > len(self.records):              # a record was published: take it now
                self.spin_until(lambda: len(self.records) >= done
                                and len(self.rmse_m) >= done)
        self.ticks += 1
        if self.valve is None:
            return None
        effort = self._answer.effort[0] if self._answer.effort else 0.0
        self._m = self.valve.step(effort)
        return self._m

    def run(self, samples):
        """
        Run lockstep samples and time their round trips.

        Parameters
        ----------
        samples : int
            Number of samples.

        Returns
        -------
        tuple of (list of float, float)
            Round-trip time of each sample [s] and the steps per second [1/s].

        """
        latencies = []
        start = time.perf_counter()
        for _ in range(samples):
            self.tick()
            latencies.append(self.latency_s)
        return latencies, samples / (time.perf_counter() - start)

    def set_supply(self, dp_pa):
        """Set the supply to ``dp_pa`` gauge [Pa] and hold until settled (offline bench)."""
        cfg = self.config
        self.valve.set_supply_setpoint(dp_pa)
        ambient = cfg.params.supply.ambient_pressure
        need, ok = int(cfg.supply_settle_time * self.rate_hz), 0
        for _ in range(int(cfg.max_wait * self.rate_hz)):
            m = self.tick()
            ok = ok + 1 if abs(m.supply_pressure_pa - ambient - dp_pa) < \
                cfg.supply_tolerance_pa else 0
            if ok >= need:
                return
        raise TimeoutError('supply did not settle')

    def run_trial(self):
        """Request a trial over the service and tick until its record arrived."""
        trigger = self._types[2]
        n = len(self.records)
        assert self.call(self.start_client, trigger.Request()).success
        for _ in range(int(self.config.max_wait * self.rate_hz)):
            self.tick()
            if len(self.records) > n:
                return self.records[-1]
        raise TimeoutError('no trial finished')

    def destroy(self):
        """Take the node off the executor and destroy it."""
        self.executor.remove_node(self.node)
        self.node.destroy_node()

"""
A minimal host of the valve protocol, for tests, benchmarks and bring-up (imports no ROS).

A development tool: no node imports it (see :mod:`poppet_valve_ros.testing`).

:class:`EchoHost` answers every valid VALVE_STATE with a VALVE_COMMAND naming its tick, in
the bus thread (``bus.recv``, no Notifier), and records heartbeats, emergencies and supply
states. It is what the ``can_bridge`` node does without ROS, and no more. Run as a module
it drives one scripted session and prints a JSON summary (used by the cross-process
tests)::

    python -m poppet_valve_ros.testing.echo_host --interface socketcan --channel vcan0
"""

import argparse
import contextlib
import hashlib
import json
import math
import sys
import threading
import time

import can
from poppet_valve_ros.can_codec import Emergency
from poppet_valve_ros.can_codec import FrameDecodeError
from poppet_valve_ros.can_codec import Heartbeat
from poppet_valve_ros.can_codec import SupplyState
from poppet_valve_ros.can_codec import ValveFlow
from poppet_valve_ros.can_codec import ValveMode
from poppet_valve_ros.can_codec import ValvePressure
from poppet_valve_ros.can_codec import ValveProtocol
from poppet_valve_ros.can_codec import ValveState
from poppet_valve_ros.can_codec.protocol import DEFAULT_SUPPLY_NODE_ID
from poppet_valve_ros.firmware.emulator import FirmwareConfig
from poppet_valve_ros.firmware.emulator import ValveFirmware

#: Amplitude of the default test current profile [A].
PROFILE_AMPLITUDE_A = 0.03
#: Period of the default test current profile [ticks].
PROFILE_PERIOD_TICKS = 800


def sine_current(tick):
    """
    Return the default test current profile, a zero-mean sine of the tick.

    Parameters
    ----------
    tick : int
        Wire tick.

    Returns
    -------
    float
        Coil current [A], amplitude :data:`PROFILE_AMPLITUDE_A`.

    """
    return PROFILE_AMPLITUDE_A * math.sin(2.0 * math.pi * tick / PROFILE_PERIOD_TICKS)


def sine_policy(enable_tick=0):
    """
    Return a host policy: DISABLE before ``enable_tick``, then ENABLE with the sine profile.

    Ticks before ``enable_tick`` get the safe current whether answered or left to the
    firmware's idle pace, so a trace from ``enable_tick`` on is the same for a seed however
    fast the host came up.

    Parameters
    ----------
    enable_tick : int, optional
        First wire tick answered with ENABLE (default 0).

    Returns
    -------
    callable
        ``policy(state) -> (mode, current_a)`` for :meth:`EchoHost.run_lockstep`.

    """
    def policy(state):
        if state.tick < enable_tick:
            return ValveMode.DISABLE, 0.0
        return ValveMode.ENABLE, sine_current(state.tick)
    return policy


def trace_digest(trace):
    """
    Return a SHA-256 of a trace, to compare traces across processes bit for bit.

    Parameters
    ----------
    trace : list of tuple
        Rows of floats and ints (e.g. from :meth:`EchoHost.run_lockstep`).

    Returns
    -------
    str
        Hex digest of the rows' ``repr``.

    """
    return hashlib.sha256(repr(list(trace)).encode()).hexdigest()


class EchoHost:
    """
    Minimal lockstep/realtime host of one valve and its regulator on a python-can bus.

    Parameters
    ----------
    bus : can.BusABC
        Open bus (the caller shuts it down).
    node_id : int within [1, 15], optional
        Valve node id (default 1).
    supply_node_id : int within [1, 15] or None, optional
        Regulator node id (default 15).

    Attributes
    ----------
    heartbeats : dict of int to Heartbeat
        Newest heartbeat per node id.
    counters : dict of (int, str) to int
        Newest value of each multiplexed heartbeat counter, by (node id, counter name).
    emcys : list of Emergency
        Every emergency received, in order.
    supply : SupplyState or None
        Newest supply state (pressures absolute [Pa]).
    pressures : dict of int to float
        Upstream pressure [Pa] by wire tick (newest per tick).
    rejects : dict of str to int
        Frames this host rejected, by cause.

    """

    def __init__(self, bus, node_id=1, supply_node_id=DEFAULT_SUPPLY_NODE_ID):
        self.bus = bus
        self.protocol = ValveProtocol(node_id, supply_node_id=supply_node_id)
        self._own = {self.protocol.arbitration_id('VALVE_COMMAND')}
        if supply_node_id is not None:
            self._own.add(self.protocol.arbitration_id('SUPPLY_COMMAND', supply_node_id))
        self.heartbeats = {}
        self.counters = {}
        self.emcys = []
        self.supply = None
        self.pressures = {}
        #: Mass flows of the VALVE_FLOW frames received, by tick [kg/s].
        self.flows = {}
        self.rejects = {}

    def send_command(self, tick, current_a, mode=ValveMode.ENABLE):
        """
        Send one VALVE_COMMAND.

        Parameters
        ----------
        tick : int within [0, 65535]
            Tick answered.
        current_a : float
            Coil current setpoint [A].
        mode : ValveMode, optional
            Requested mode (default ENABLE).

        """
        arbitration_id, data = self.protocol.encode_command(current_a, mode, tick)
        self.bus.send(can.Message(arbitration_id=arbitration_id, data=data,
                                  is_extended_id=False))

    def send_supply(self, setpoint_pa):
        """
        Send one SUPPLY_COMMAND.

        Parameters
        ----------
        setpoint_pa : float
            Absolute supply pressure setpoint [Pa].

        """
        arbitration_id, data = self.protocol.encode_supply_command(setpoint_pa)
        self.bus.send(can.Message(arbitration_id=arbitration_id, data=data,
                                  is_extended_id=False))

    def poll(self, timeout):
        """
        Receive one frame and return it if it is a VALID frame of the served nodes.

        Parameters
        ----------
        timeout : float
            Longest wait [s].

        Returns
        -------
        frame or None
            The decoded frame (heartbeats, emergencies, supply states, pressures and flows
            are also recorded), or None on timeout, a foreign or own frame, or a reject.

        """
        message = self.bus.recv(timeout)
        if message is None or message.is_error_frame or message.arbitration_id in self._own:
            return None
        try:
            frame = self.protocol.receive(message.arbitration_id, message.data,
                                          time.monotonic(), is_extended_id=message.is_extended_id)
        except FrameDecodeError as exc:
            if exc.cause not in ('unknown_id', 'other_node'):
                self.rejects[exc.cause] = self.rejects.get(exc.cause, 0) + 1
            return None
        if isinstance(frame, ValvePressure):
            self.pressures[frame.tick] = frame.pressure_pa
        elif isinstance(frame, ValveFlow):
            self.flows[frame.tick] = frame.mass_flow_kg_s
        elif isinstance(frame, Heartbeat):
            self.heartbeats[frame.node_id] = frame
            self.counters[(frame.node_id, frame.diag_select.name.lower())] = frame.diag_value
        elif isinstance(frame, Emergency):
            self.emcys.append(frame)
        elif isinstance(frame, SupplyState):
            self.supply = frame
        return frame

    def wait_for(self, predicate, timeout):
        """
        Poll frames until ``predicate(frame)`` is true.

        Parameters
        ----------
        predicate : callable
            Called with every valid frame.
        timeout : float
            Longest wait [s].

        Returns
        -------
        frame or None
            The first frame that satisfied the predicate, None on timeout.

        """
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            frame = self.poll(remaining)
            if frame is not None and predicate(frame):
                return frame

    def run_lockstep(self, n_ticks, policy=None, timeout=10.0, stop_tick=None, until=None):
        """
        Answer valid states until ``n_ticks`` distinct ticks (or ``stop_tick``) were seen.

        Every valid VALVE_STATE (resends included) is answered at once with
        ``policy(state)``; the first state of each tick goes into the trace.

        Parameters
        ----------
        n_ticks : int
            Number of distinct ticks to record.
        policy : callable, optional
            ``policy(state) -> (mode, current_a)``; default ENABLE with
            :func:`sine_current` of the tick.
        timeout : float, optional
            Longest run time [s].
        stop_tick : int, optional
            Also stop once a state of this wire tick or later is recorded.
        until : callable, optional
            Also stop once ``until()`` is true (asked after each answer, and at least
            every 50 ms), e.g. ``threading.Event.is_set`` of another thread.

        Returns
        -------
        list of tuple
            ``(tick, position_m, current_a, enabled, saturated, watchdog_tripped, fault)``
            per tick, in order (fewer rows on timeout).

        """
        policy = policy or sine_policy()
        trace = []
        deadline = time.monotonic() + timeout
        while len(trace) < n_ticks and not (until is not None and until()):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            frame = self.poll(remaining if until is None else min(remaining, 0.05))
            if not isinstance(frame, ValveState):
                continue
            if not trace or trace[-1][0] != frame.tick:
                trace.append((frame.tick, frame.position_m, frame.current_a, frame.enabled,
                              frame.saturated, frame.watchdog_tripped, frame.fault))
            mode, current = policy(frame)
            self.send_command(frame.tick, current, mode)
            if stop_tick is not None and frame.tick >= stop_tick:
                break
        return trace


@contextlib.contextmanager
def emulated_valve(channel, rate_hz, seed=1, warmup_ticks=20, bus_bitrate=None):
    """
    Yield an echo host in lockstep with the firmware emulator on a python-can virtual bus.

    The emulator runs in a thread of this process; the host has answered ``warmup_ticks``
    ticks (the E2E streams are in step) when the block starts. Both buses are shut down and
    the emulator stopped when it ends.

    Parameters
    ----------
    channel : str
        Name of the ``virtual`` channel (open another bus on it to watch the frames).
    rate_hz : float
        Simulated tick rate [Hz].
    seed : int, optional
        Simulation seed.
    warmup_ticks : int, optional
        Ticks answered before the block starts.
    bus_bitrate : int, optional
        The emulator models this bus bit rate (``FirmwareConfig.bus_bitrate``).

    Yields
    ------
    tuple of (EchoHost, ValveFirmware)
        The host and the emulator.

    """
    fw_bus = can.Bus(interface='virtual', channel=channel)
    host_bus = can.Bus(interface='virtual', channel=channel)
    thread = None
    try:
        firmware = ValveFirmware(fw_bus, FirmwareConfig(seed=seed, rate_hz=rate_hz,
                                                        bus_bitrate=bus_bitrate))
        thread = threading.Thread(target=firmware.run, daemon=True)
        thread.start()
        host = EchoHost(host_bus)
        host.run_lockstep(warmup_ticks, sine_policy(0))
        yield host, firmware
    finally:
        if thread is not None:
            firmware.stop()
            thread.join()
        fw_bus.shutdown()
        host_bus.shutdown()


def _lockstep_session(host, args, summary):
    host.wait_for(lambda f: isinstance(f, ValveState), 10.0)
    start = time.perf_counter()
    stop_tick = args.enable_tick + args.ticks - 1
    trace = host.run_lockstep(stop_tick + 1, sine_policy(args.enable_tick), timeout=30.0,
                              stop_tick=stop_tick)
    elapsed = time.perf_counter() - start
    rows = [row for row in trace if row[0] >= args.enable_tick]
    summary.update(ticks=len(rows), ticks_per_s=len(trace) / elapsed,
                   digest=trace_digest(rows), first_tick=trace[0][0] if trace else None)
    # Stop answering: the watchdog must put the valve in SAFE.
    t_stop = time.monotonic()
    state = host.wait_for(lambda f: isinstance(f, ValveState) and f.watchdog_tripped, 2.0)
    summary['safe_after_s'] = None if state is None else time.monotonic() - t_stop
    beat = host.wait_for(lambda f: isinstance(f, Heartbeat) and f.node_id == args.node_id,
                         1.0)
    summary['heartbeat_state'] = None if beat is None else beat.state.name
    return len(rows) == args.ticks


def _supply_session(host, args, summary):
    host.wait_for(lambda f: isinstance(f, SupplyState), 2.0)
    summary['supply_before_pa'] = host.supply.pressure_pa if host.supply else None
    end = time.monotonic() + args.supply_wait
    while time.monotonic() < end:
        host.send_supply(args.supply_pa)
        host.wait_for(lambda f: False, 0.05)
    summary['supply_after_pa'] = host.supply.pressure_pa if host.supply else None
    summary['supply_setpoint_pa'] = host.supply.setpoint_pa if host.supply else None
    return host.supply is not None


def main(argv=None):
    """
    Run a scripted session against a valve and print a JSON summary to stdout.

    Sessions: ``lockstep`` answers DISABLE up to ``--enable-tick``, then ENABLE with the
    sine profile for ``--ticks`` ticks (trace digest, tick rate), then stops answering and
    times the watchdog; ``supply`` sends a supply setpoint for ``--supply-wait`` seconds
    and reports the supply pressure before and after.

    Parameters
    ----------
    argv : list of str, optional
        Command-line arguments without the program name.

    Returns
    -------
    int
        0 if the session completed, 1 otherwise.

    """
    parser = argparse.ArgumentParser(prog='echo_host', description=__doc__.split('\n')[1])
    parser.add_argument('--interface', required=True)
    parser.add_argument('--channel', required=True)
    parser.add_argument('--node-id', type=int, default=1)
    parser.add_argument('--session', choices=('lockstep', 'supply'), default='lockstep')
    parser.add_argument('--ticks', type=int, default=2000)
    parser.add_argument('--enable-tick', type=int, default=50)
    parser.add_argument('--supply-pa', type=float, default=301_325.0)
    parser.add_argument('--supply-wait', type=float, default=1.0)
    args = parser.parse_args(argv)
    summary = {'session': args.session}
    with can.Bus(interface=args.interface, channel=args.channel) as bus:
        host = EchoHost(bus, node_id=args.node_id)
        session = _lockstep_session if args.session == 'lockstep' else _supply_session
        ok = session(host, args, summary)
        summary['host_rejects'] = host.rejects
        summary['counters'] = {'%d.%s' % key: value for key, value in host.counters.items()}
    print(json.dumps(summary), flush=True)
    return 0 if ok else 1


if __name__ == '__main__':
    sys.exit(main())

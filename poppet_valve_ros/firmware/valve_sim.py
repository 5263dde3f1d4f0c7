"""
``valve_sim``: the valve firmware emulator on any python-can bus (imports no ROS).

Opens ``can.Bus(interface=..., channel=...)``, runs
:class:`~poppet_valve_ros.firmware.emulator.ValveFirmware` until SIGINT or SIGTERM, shuts
the bus down and prints a one-line status to stderr every few seconds. Examples::

    valve_sim --interface socketcan --channel vcan0 --node-id 1
    valve_sim --interface udp_multicast --channel 239.74.163.2 --mode realtime --rate 1000
"""

import argparse
import os
import signal
import sys

import can
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.firmware.emulator import DEFAULT_IDLE_RATE_HZ
from poppet_valve_ros.firmware.emulator import DEFAULT_MAX_AGE_TICKS
from poppet_valve_ros.firmware.emulator import DEFAULT_RATE_HZ
from poppet_valve_ros.firmware.emulator import DEFAULT_RETRY_S
from poppet_valve_ros.firmware.emulator import DEFAULT_SUPPLY_NODE_ID
from poppet_valve_ros.firmware.emulator import DEFAULT_WATCHDOG_S
from poppet_valve_ros.firmware.emulator import FirmwareConfig
from poppet_valve_ros.firmware.emulator import LOCKSTEP
from poppet_valve_ros.firmware.emulator import MODES
from poppet_valve_ros.firmware.emulator import RETRY_MAX_S
from poppet_valve_ros.firmware.emulator import ValveFirmware
from poppet_valve_ros.launcher import watch_parent
from poppet_valve_ros.valve_model.params import ValveParams

#: Default period of the status line on stderr [s].
STATUS_PERIOD_S = 5.0
#: Exit status for bad arguments or configuration (as argparse).
EXIT_USAGE = 2
#: Exit status when the bus cannot be opened.
EXIT_BUS = 1


def _supply_node(text):
    if text.lower() in ('none', '0', 'off'):
        return None
    return int(text)


def build_parser():
    """
    Build the command-line parser of ``valve_sim``.

    Returns
    -------
    argparse.ArgumentParser
        The parser; ``--help`` prints the usage and exits 0.

    """
    parser = argparse.ArgumentParser(
        prog='valve_sim',
        description='Firmware emulator of the poppet valve (and its supply regulator) on a '
                    'python-can bus, speaking config/poppet_valve.dbc.')
    parser.add_argument('--interface', required=True,
                        help='python-can interface, e.g. socketcan, udp_multicast, virtual')
    parser.add_argument('--channel', required=True, help='python-can channel, e.g. vcan0')
    parser.add_argument('--node-id', type=int, default=1, help='valve node id 1..15 (1)')
    parser.add_argument('--supply-node-id', type=_supply_node, default=DEFAULT_SUPPLY_NODE_ID,
                        help='regulator node id 1..15, or none (%d)' % DEFAULT_SUPPLY_NODE_ID)
    parser.add_argument('--mode', choices=MODES, default=LOCKSTEP,
                        help='tick pacing (lockstep)')
    parser.add_argument('--rate', type=float, default=None,
                        help='control tick rate [Hz] (lockstep %g, realtime %g)'
                        % (DEFAULT_RATE_HZ['lockstep'], DEFAULT_RATE_HZ['realtime']))
    parser.add_argument('--config', '--params', dest='config', default=None,
                        help='physics YAML for ValveParams.from_yaml (default: built-in)')
    parser.add_argument('--seed', type=int, default=0, help='simulation seed (0)')
    parser.add_argument('--watchdog', type=float, default=None,
                        help='command watchdog [s] (lockstep %g, realtime %g)'
                        % (DEFAULT_WATCHDOG_S['lockstep'], DEFAULT_WATCHDOG_S['realtime']))
    parser.add_argument('--idle-rate', type=float, default=None,
                        help='lockstep ticks/s while not enabled and unanswered '
                        '(min(rate, %g); 0: none, for valve-loop mode)' % DEFAULT_IDLE_RATE_HZ)
    parser.add_argument('--retry', type=float, default=DEFAULT_RETRY_S,
                        help='lockstep wait before the first resend of an unanswered state '
                        '[s] (%g; doubled at each resend of it, up to %g)'
                        % (DEFAULT_RETRY_S, RETRY_MAX_S))
    parser.add_argument('--max-age', type=int, default=DEFAULT_MAX_AGE_TICKS,
                        help='realtime: oldest accepted command [ticks] (%d)'
                        % DEFAULT_MAX_AGE_TICKS)
    parser.add_argument('--safe-current', type=float, default=0.0,
                        help='coil current when not enabled [A] (0)')
    parser.add_argument('--supply-pa', type=float, default=None,
                        help='absolute regulator setpoint at boot [Pa] (ambient)')
    parser.add_argument('--boot-id', type=int, default=None,
                        help='heartbeat boot id 0..255 (random)')
    parser.add_argument('--bitrate', type=int, default=None, help='bus bitrate [bit/s]')
    parser.add_argument('--bus-bitrate', type=int, default=None, metavar='BIT/S',
                        help='model this bit rate on a bus without bit time (virtual, '
                             'udp_multicast): no more bits per second than such a bus '
                             'carries (default: no model)')
    parser.add_argument('--fd', action='store_true', help='open the bus with fd=True')
    parser.add_argument('--status-period', type=float, default=STATUS_PERIOD_S,
                        help='period of the status line on stderr [s] (%g)' % STATUS_PERIOD_S)
    parser.add_argument('--nice', type=int, default=0,
                        help='add this to the process\'s nice value (-20..19; below 0 needs '
                             'root or CAP_SYS_NICE): a real valve runs on a processor of its '
                             'own, and on a busy host a negative value keeps the emulated '
                             'firmware on time (its watchdog, its heartbeat) (0)')
    return parser


def _renice(increment):
    """Change the nice value; say so (or why not) on stderr, never fail."""
    if increment == 0:
        return
    try:
        value = os.nice(increment)
    except OSError as exc:
        print('valve_sim: nice %+d refused (%s); running at the inherited priority'
              % (increment, exc), file=sys.stderr, flush=True)
    else:
        print('valve_sim: nice value now %d' % value, file=sys.stderr, flush=True)


def _print_status(firmware):
    print(firmware.status_line(), file=sys.stderr, flush=True)


def main(argv=None):
    """
    Run the emulator until SIGINT or SIGTERM.

    Parameters
    ----------
    argv : list of str, optional
        Command-line arguments without the program name (default ``sys.argv[1:]``).

    Returns
    -------
    int
        Exit status: 0 after a clean stop, 1 if the bus cannot be opened, 2 for bad
        arguments or configuration.

    """
    args = build_parser().parse_args(argv)
    watch_parent()          # started by the project: end with the process that did
    _renice(args.nice)
    try:
        params = ValveParams.from_yaml(args.config) if args.config else ValveParams()
        config = FirmwareConfig(
            node_id=args.node_id, supply_node_id=args.supply_node_id, mode=args.mode,
            rate_hz=args.rate, watchdog_s=args.watchdog, idle_rate_hz=args.idle_rate,
            retry_s=args.retry, max_age_ticks=args.max_age, safe_current_a=args.safe_current,
            seed=args.seed, initial_supply_pa=args.supply_pa, boot_id=args.boot_id,
            bus_bitrate=args.bus_bitrate)
    except ValveConfigError as exc:
        print('valve_sim: %s' % exc, file=sys.stderr)
        return EXIT_USAGE
    bus_kwargs = {}
    if args.bitrate is not None:
        bus_kwargs['bitrate'] = args.bitrate
    if args.fd:
        bus_kwargs['fd'] = True
    try:
        bus = can.Bus(interface=args.interface, channel=args.channel, **bus_kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        print('valve_sim: cannot open %s channel %s: %s' % (args.interface, args.channel, exc),
              file=sys.stderr)
        return EXIT_BUS
    try:
        firmware = ValveFirmware(bus, config, params)
    except ValveConfigError as exc:
        bus.shutdown()
        print('valve_sim: %s' % exc, file=sys.stderr)
        return EXIT_USAGE

    def _on_signal(signum, frame):
        firmware.stop()

    previous = {sig: signal.signal(sig, _on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    print('valve_sim: node %d (regulator %s) %s at %g Hz on %s %s, boot id %d, watchdog %g s'
          % (config.node_id, config.supply_node_id, config.mode, firmware.rate_hz,
             args.interface, args.channel, firmware.boot_id, firmware.watchdog_s),
          file=sys.stderr, flush=True)
    try:
        firmware.run(status_callback=_print_status, status_period_s=args.status_period)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        bus.shutdown()
        _print_status(firmware)
    return 0


if __name__ == '__main__':
    sys.exit(main())

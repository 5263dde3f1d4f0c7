"""
The paper's procedure in valve-loop mode over CAN, without ROS.

:class:`ValveLoopBench` is a bench of :func:`~poppet_valve_ros.experiment.offline.learn_table`
and :func:`~poppet_valve_ros.experiment.offline.evaluate` (``set_supply``, ``run_trial``):
the emulated firmware runs in a thread on a python-can ``virtual`` channel (lockstep: its
simulated clock advances only while it has work, so a trial is the same tick sequence as
offline), and a :class:`~poppet_valve_ros.valve_loop.host.ValveLoopHost` moves the program
and the log. The supply settles as offline, on the valve's SETTLE: the valve runs until
the supply stayed within the tolerance for ``supply_settle_time``.
"""

import inspect
import threading
import uuid

import can
import numpy as np
from poppet_valve_ros.controllers.control_loop import ControlLoop
from poppet_valve_ros.controllers.pid import PidGains
from poppet_valve_ros.firmware.emulator import FirmwareConfig
from poppet_valve_ros.firmware.emulator import ValveFirmware
from poppet_valve_ros.references import paper_reference
from poppet_valve_ros.valve_loop.host import ValveLoopHost
from poppet_valve_ros.valve_loop.records import program_for
from poppet_valve_ros.valve_loop.records import record_of


class ValveLoopBench:
    """
    Emulated valve in valve-loop mode and its host, one virtual CAN channel.

    Parameters
    ----------
    config : poppet_valve_ros.experiment.offline.ExperimentConfig
        Run settings (seed, rate, supply settling, physics).
    channel : str, optional
        The virtual channel (default: a fresh one); a tap bus on it sees every frame.

    Attributes
    ----------
    firmware : ValveFirmware
        The emulated valve (its ``stats`` count the transfers).
    host : ValveLoopHost
        The host's side.

    """

    def __init__(self, config, channel=None):
        self.config = config
        self.reference = paper_reference(config.sample_rate_hz)
        self.gains = PidGains()
        self.current_limit_a = config.params.poppet.current_limit
        self.ambient_pa = config.params.supply.ambient_pressure
        channel = channel or 'valve_loop_%s' % uuid.uuid4().hex[:8]
        self._buses = [can.Bus(interface='virtual', channel=channel,
                               receive_own_messages=False) for _ in range(2)]
        self.firmware = ValveFirmware(self._buses[0], FirmwareConfig(
            seed=config.seed, rate_hz=config.sample_rate_hz, watchdog_s=2.0, idle_rate_hz=0.0,
            initial_position_m=self.reference.start), config.params)
        self._thread = threading.Thread(target=self.firmware.run, name='valve_firmware',
                                        daemon=True)
        self._thread.start()
        self.host = ValveLoopHost.for_bus(self._buses[1], timeout_s=30.0)
        self.last_mass_flow = np.zeros(0)
        self._program_id = 0
        hold_time = inspect.signature(ControlLoop).parameters['hold_time'].default
        self._hold_ticks = max(1, int(round(hold_time * config.sample_rate_hz)))
        self.host.wait_boot()
        # A first program gives the valve its hold position before it is engaged.
        self.host.download(self._program(np.zeros(len(self.reference)), 0.0))
        self.host.engage()

    def _program(self, feedforward, dp_init_pa):
        self._program_id = (self._program_id + 1) & 0xFFFF
        return program_for(self._program_id, self.host.boot_id, self.reference,
                           feedforward, dp_init_pa, self.gains, self.current_limit_a)

    def set_supply(self, dp_pa):
        """
        Set the regulator to ``dp_pa`` gauge [Pa]; hold until the supply settled.

        The valve's SETTLE: it runs until the supply stayed within ``supply_tolerance_pa``
        for ``supply_settle_time``, tick by tick as the offline bench checks it.

        Raises
        ------
        ValveTimeoutError
            When the supply does not settle within the valve's limit.

        """
        cfg = self.config
        self.host.set_supply(self.ambient_pa + dp_pa)
        self.host.settle(cfg.supply_tolerance_pa, cfg.supply_settle_time)

    def run_trial(self, table=None, feedforward=None):
        """
        Run one trial in the valve; return its :class:`TrialRecord` (host loop's form).

        The valve parked after the last trial's settle; it first holds for ``hold_time``
        (a HOLD) and reports the ``dP_init`` for the row, then starts at once: the ticks
        are those of the offline bench's settle, hold and trial.
        """
        dp = self.host.hold(self._hold_ticks)
        if callable(feedforward):
            row = feedforward(dp)
        elif feedforward is not None:
            row = feedforward
        elif table is not None:
            row = table.interpolate(dp)
        else:
            row = np.zeros(len(self.reference))
        program = self._program(row, dp)
        self.host.download(program)
        self.host.start(program.program_id)
        log = self.host.wait_log(program.program_id)
        return record_of(log, program.program_id, self.reference.name, self.gains)

    def close(self):
        """Stop the valve and close the channel."""
        self.firmware.stop()
        self._thread.join(timeout=5.0)
        for bus in self._buses:
            bus.shutdown()

    def __enter__(self):
        """Return the bench."""
        return self

    def __exit__(self, *exc):
        """Close the bench."""
        self.close()

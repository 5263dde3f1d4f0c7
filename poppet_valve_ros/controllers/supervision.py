"""
The controller's supervision: safe-state latch, trial faults, held trial records.

:class:`Supervisor` decides what the controller does about the valve's health and about the
timing of its own samples; it owns no clock and no transport. Its inputs are plain values:
a :class:`StatusSnapshot` (one ``valve/status`` message, as the bridge's
:class:`~poppet_valve_ros.bridge.ValveStatus` plus its stamp), sample stamps [ns] and the
wall time [s] the caller passes in. It drives the :class:`~poppet_valve_ros.controllers.
control_loop.ControlLoop` it is given (marks trial faults, disables it) and returns what
must be published or answered; the controller node is the adapter that turns those into
topics, service responses and log lines.

Rules:

* **Safe state.** While the loop is enabled, the valve declared lost, the firmware entering
  SAFE (watchdog) or FAULT from any other state, or a valve reboot latch the safe state:
  the loop is disabled (a running trial is invalid) and enabling or starting a trial is
  refused, with the reason, until :meth:`Supervisor.reset_fault`, itself refused while the
  valve is still lost. Seen while the loop is disabled, none of these latches.
* **Trial faults** from the bridge's counts between two statuses: state samples lost on the
  bus, commands too late to send, the bus going off or gone, the status restarting (a new
  ``boot_id``: valve or bridge restarted). They mark the running trial and every held record
  whose end the older status did not yet cover.
* **Held records.** A finished trial is held until a status stamped at or after its last
  sample arrives (so a fault reported just after the trial still counts), at most
  ``status_timeout`` [s], then it is released with a fault; it is released at once if no
  status was ever received.
* **Sample timing.** A stamp gap between two state samples larger than ``max_sample_gap``
  [s], or a command published more than ``command_deadline`` [s] after its sample's stamp,
  marks the trial faulty; 0 disables either check.
"""

import dataclasses
import typing

from poppet_valve_ros.controllers.control_loop import Phase
from poppet_valve_ros.controllers.control_loop import TrialRecord

#: Firmware states that latch the safe state when entered from any other state.
SAFE_FIRMWARE_STATES = ('SAFE', 'FAULT')
#: Bus states that mark a running trial faulty when entered.
DEAD_BUS_STATES = ('bus_off', 'gone')
#: Bridge counts that mark a running trial faulty when they grow: name -> fault text.
TRIAL_FAULT_COUNTS = {'lost_samples': 'state samples lost on the bus',
                      'late_commands': 'commands too late to send'}
#: What to do about a latched safe state (the end of every refusal while latched).
RESET_HINT = 'call controller/reset_fault, then controller/enable'


#: Fields of a ``valve/status`` message after its stamp: (name, type), in message order;
#: the same as the bridge's :class:`~poppet_valve_ros.bridge.ValveStatus`, whose docstring
#: gives their meaning (the controller does not import the bridge, which knows CAN).
STATUS_FIELDS = (('level', str), ('message', str), ('liveness', str), ('firmware_state', str),
                 ('fault_code', str), ('boot_id', int), ('reboots', int), ('bus_state', str),
                 ('lost_samples', int), ('late_commands', int), ('stale_commands', int),
                 ('watchdog_trips', int))

StatusSnapshot = dataclasses.make_dataclass(
    'StatusSnapshot', (('stamp_ns', int),) + STATUS_FIELDS, frozen=True,
    namespace={'__module__': __name__})
StatusSnapshot.__doc__ = """
    One ``valve/status`` message as plain values.

    Attributes
    ----------
    stamp_ns : int
        When the bridge took the counts [ns, ROS system clock].
    others
        The fields of :data:`STATUS_FIELDS`, in that order, as documented by the bridge's
        :class:`~poppet_valve_ros.bridge.ValveStatus` (counts since the bridge started;
        ``stale_commands`` and ``watchdog_trips`` are shown, not used: about a second late).

    """


@dataclasses.dataclass(frozen=True)
class Decision:
    """
    The answer to a request: accepted or refused, and why.

    Attributes
    ----------
    accepted : bool
        The request may go ahead.
    message : str
        Why it was refused, what to do about it; or, accepted, what was done ('' if nothing
        to say).

    """

    accepted: bool
    message: str = ''


@dataclasses.dataclass(frozen=True)
class StatusOutcome:
    """
    What a status changed.

    Attributes
    ----------
    latched : str or None
        The reason of the safe state latched by this status, or None.
    records : list of TrialRecord
        Trial records to publish now, in order.

    """

    latched: typing.Optional[str]
    records: list


@dataclasses.dataclass
class HeldRecord:
    """
    A finished trial record waiting for a status that covers its end.

    Attributes
    ----------
    record : TrialRecord
        The record (its faults may still grow).
    end_stamp_ns : int
        Stamp of its last sample [ns].
    deadline_s : float
        Wall time it is released at without such a status [s].
    timeout_s : float
        The wait it was given [s] (quoted in the fault of a release at the deadline).

    """

    record: TrialRecord
    end_stamp_ns: int
    deadline_s: float
    timeout_s: float


class Supervisor:
    """
    Safe-state latch, trial fault marking and held records of one controller.

    Attributes
    ----------
    safe_reason : str or None
        Why the safe state is latched; None when not latched.
    safe_latches : int
        Times the safe state was latched.
    status : StatusSnapshot or None
        The last status received; None before the first.
    held : list of HeldRecord
        Finished records waiting for a covering status. Mutated in place, never rebound, so
        a caller may keep a reference and test it for emptiness without a call.

    """

    def __init__(self):
        self.safe_reason = None
        self.safe_latches = 0
        self.status = None
        self.held = []

    # -- valve status ------------------------------------------------------------------

    def on_status(self, status, loop, now_s):
        """
        Take one status: mark trial faults, latch the safe state, release held records.

        The first status only sets the baseline (nothing is compared); without a loop
        (controller unconfigured) only the status is kept.

        Parameters
        ----------
        status : StatusSnapshot
            The new status.
        loop : ControlLoop or None
            The controller's loop.
        now_s : float
            Wall time [s] (monotonic; the clock of :meth:`finish`).

        Returns
        -------
        StatusOutcome
            The reason if this status latched the safe state; the records to publish.

        """
        previous, self.status = self.status, status
        if previous is None or loop is None:
            return StatusOutcome(None, [])
        for fault in self._trial_faults(previous, status):
            loop.mark_fault(fault)
            for held in self.held:
                if previous.stamp_ns <= held.end_stamp_ns and fault not in held.record.faults:
                    held.record.faults.append(fault)
        records = []
        reason = self._safe_cause(previous, status)
        latched = None
        if reason is not None and loop.phase is not Phase.DISABLED and self.safe_reason is None:
            records = self.latch(reason, loop)
            latched = reason
        records += self.release(now_s, status.stamp_ns)
        return StatusOutcome(latched, records)

    @staticmethod
    def _trial_faults(before, now):
        """
        Return the trial faults between two statuses (list of str).

        The bridge's own counts, exact and at once. The firmware's (stale commands, watchdog
        trips) come through the multiplexed heartbeat about a second late, so they would
        judge the wrong trial; a trip shows at once as the SAFE state anyway.
        """
        faults = []
        same_boot = now.boot_id == before.boot_id
        for name, text in TRIAL_FAULT_COUNTS.items():
            grew = getattr(now, name) - getattr(before, name)
            if grew > 0 and same_boot:
                faults.append(f'{grew} {text}')
        if now.bus_state in DEAD_BUS_STATES and before.bus_state != now.bus_state:
            faults.append(f'CAN bus {now.bus_state}')
        if not same_boot:                   # -1: a bridge that has not heard the valve yet
            faults.append(f'valve status restarted (boot_id {before.boot_id} -> '
                          f'{now.boot_id}: valve or bridge restarted)')
        return faults

    @staticmethod
    def _safe_cause(before, now):
        """Return why this status change calls for the safe state (str), or None."""
        if now.liveness == 'lost' and before.liveness != 'lost':
            return now.message
        if now.firmware_state in SAFE_FIRMWARE_STATES and \
                before.firmware_state not in SAFE_FIRMWARE_STATES:
            # From ACTIVE, or from UNKNOWN (a restarted bridge's first heartbeat); enabling
            # a valve already in SAFE is the bridge's re-arm, no transition here.
            what = 'valve watchdog tripped' if now.firmware_state == 'SAFE' else 'valve fault'
            return (f'{what}: {now.firmware_state} (fault {now.fault_code}, was '
                    f'{before.firmware_state})')
        if now.reboots > before.reboots:
            return f'valve rebooted (boot_id {now.boot_id})'
        return None

    def latch(self, reason, loop):
        """
        Latch the safe state and stop the loop.

        Parameters
        ----------
        reason : str
            Why (kept in :attr:`safe_reason`).
        loop : ControlLoop or None
            The loop to stop (a running trial is marked ``safe state: <reason>``).

        Returns
        -------
        list of TrialRecord
            The records to publish now (see :meth:`stop`).

        """
        self.safe_reason = reason
        self.safe_latches += 1
        return self.stop(loop, f'safe state: {reason}')

    def stop(self, loop, reason):
        """
        Disable the loop, a running trial marked invalid with ``reason``; release all held.

        Held records are finished trials: they go out as they are (the stop came after
        them).

        Parameters
        ----------
        loop : ControlLoop or None
            The loop (None: nothing to stop, nothing released).
        reason : str
            The fault of a running trial.

        Returns
        -------
        list of TrialRecord
            Records completed by the stop, then the held ones.

        """
        if loop is None:
            return []
        loop.mark_fault(reason)
        loop.enable(False)
        records = loop.pop_completed()
        records.extend(held.record for held in self.held)
        self.held.clear()
        return records

    # -- held records ------------------------------------------------------------------

    def finish(self, record, end_stamp_ns, now_s, timeout_s):
        """
        Take a finished trial record: hold it, or hand it back if no status ever came.

        Parameters
        ----------
        record : TrialRecord
            The record.
        end_stamp_ns : int
            Stamp of its last sample [ns].
        now_s : float
            Wall time [s] (monotonic; the clock of :meth:`release`).
        timeout_s : float
            Longest hold [s].

        Returns
        -------
        bool
            True if the record is to be published now; False if it is held.

        """
        if self.status is None:
            return True
        self.held.append(HeldRecord(record, end_stamp_ns, now_s + timeout_s, timeout_s))
        return False

    def release(self, now_s, status_stamp_ns=None):
        """
        Release the held records a status covers, or whose wait is over.

        Parameters
        ----------
        now_s : float
            Wall time [s].
        status_stamp_ns : int, optional
            Stamp of a status just received [ns]: covers records that ended at or before it.

        Returns
        -------
        list of TrialRecord
            The released records, in order; one released at its deadline has the fault
            ``no valve/status newer than the trial within <timeout> s``.

        """
        held = self.held
        if not held:
            return []
        released, keep = [], []
        for item in held:
            if status_stamp_ns is not None and status_stamp_ns >= item.end_stamp_ns:
                released.append(item.record)
            elif now_s >= item.deadline_s:
                item.record.faults.append(f'no valve/status newer than the trial within '
                                          f'{item.timeout_s} s')
                released.append(item.record)
            else:
                keep.append(item)
        held[:] = keep
        return released

    # -- sample timing -----------------------------------------------------------------

    @staticmethod
    def sample_gap_fault(previous_ns, stamp_ns, max_gap_s):
        """
        Return the fault of a gap between two state samples, or None.

        Parameters
        ----------
        previous_ns : int or None
            Stamp of the previous sample [ns]; None: none yet.
        stamp_ns : int
            Stamp of this sample [ns].
        max_gap_s : float
            Largest gap allowed [s]; 0 disables the check.

        Returns
        -------
        str or None
            ``state sample gap of <gap> s (> <max_gap_s> s)``, or None.

        """
        if max_gap_s > 0.0 and previous_ns is not None and \
                stamp_ns - previous_ns > max_gap_s * 1e9:
            return f'state sample gap of {(stamp_ns - previous_ns) * 1e-9:.6f} s (> {max_gap_s} s)'
        return None

    @staticmethod
    def command_deadline_fault(stamp_ns, now_ns, deadline_s):
        """
        Return the fault of a command published too long after its sample, or None.

        Parameters
        ----------
        stamp_ns : int
            Stamp of the answered sample [ns].
        now_ns : int
            Time the command was published [ns, the clock of the stamps].
        deadline_s : float
            Largest age allowed [s]; 0 disables the check.

        Returns
        -------
        str or None
            ``late command (> <deadline_s> s after its sample)``, or None.

        """
        if deadline_s > 0.0 and now_ns - stamp_ns > deadline_s * 1e9:
            return f'late command (> {deadline_s} s after its sample)'
        return None

    # -- requests ----------------------------------------------------------------------

    def _latched(self):
        return f'latched safe ({self.safe_reason}): {RESET_HINT}'

    def enable_decision(self, enable, active):
        """
        Decide a request to enable (or disable) the loop.

        Parameters
        ----------
        enable : bool
            True to enable, False to disable (always accepted).
        active : bool
            The controller is active (lifecycle).

        Returns
        -------
        Decision
            Refused while not active or while the safe state is latched, with the reason
            and what to do.

        """
        if not enable:
            return Decision(True)
        if not active:
            return Decision(False, 'controller not active (lifecycle): activate it first')
        if self.safe_reason is not None:
            return Decision(False, self._latched())
        return Decision(True)

    def start_trial_decision(self, active, loop):
        """
        Decide a request for a trial.

        Parameters
        ----------
        active : bool
            The controller is active (lifecycle).
        loop : ControlLoop or None
            The controller's loop.

        Returns
        -------
        Decision
            Refused while not active, while the safe state is latched or while the loop is
            disabled, each with the reason and what to do.

        """
        if not active or loop is None:
            return Decision(False, 'controller not active (lifecycle): activate it first')
        if self.safe_reason is not None:
            return Decision(False, self._latched())
        if loop.phase is Phase.DISABLED:
            return Decision(False, 'controller disabled: call controller/enable first')
        return Decision(True)

    def reset_fault(self):
        """
        Clear the safe state, unless the valve is still lost.

        Returns
        -------
        Decision
            Refused while the last status says the valve is lost (the latch stays);
            accepted with what was cleared otherwise.

        """
        status = self.status
        if status is not None and status.liveness == 'lost':
            return Decision(False, f'valve still lost ({status.message}): safe state kept; '
                                   f'call controller/reset_fault again once valve/status '
                                   f'reports it alive')
        was, self.safe_reason = self.safe_reason, None
        return Decision(True, f'safe state cleared (was: {was})' if was else 'no safe state')

"""
The bridge's valve-loop side: one thread that engages the valve and runs its trials.

In valve-loop mode the can_bridge node hands every frame its reader receives to
:meth:`ValveLoopWorker.feed`; the worker's thread keeps a
:class:`~poppet_valve_ros.valve_loop.host.ValveLoopHost` on them: it engages and
disengages the valve on request (VALVE_COMMAND is then sent by this thread only, so its
E2E counter has one owner), asks the valve for each trial's ``dP_init`` (HOLD: the valve
holds a given number of ticks and reports it), sends each trial program it is given
(download, START, upload), and lets a lockstep valve advance by ``RUN`` orders of
``idle_ticks`` (0 for a valve on its own clock) while it idles: from engagement or
:meth:`ValveLoopWorker.resume` (a new supply setpoint: the supply must settle) until the
next HOLD or program. After a trial a lockstep valve parks at the end of its settle, so
the ticks between two trials are the settle and the HOLD's, as offline, whatever the
host's wall clock did between them. Results and refusals go to the callbacks. No ROS here.
"""

import collections
import queue
import threading
import time

from poppet_valve_ros.can_codec import FirmwareState
from poppet_valve_ros.can_codec import ValveMode
from poppet_valve_ros.errors import ValveError
from poppet_valve_ros.errors import ValveTimeoutError
from poppet_valve_ros.valve_loop.blocks import TransferCause
from poppet_valve_ros.valve_loop.blocks import TransferError
from poppet_valve_ros.valve_loop.host import HostStopped
from poppet_valve_ros.valve_loop.host import TransferRefused
from poppet_valve_ros.valve_loop.host import ValveLoopHost

#: Wait of the idle worker between two looks at its requests [s].
IDLE_PUMP_S = 0.02
#: Longest wait for the end of an idle RUN [s] (its answer lost: the worker goes on).
IDLE_RUN_TIMEOUT_S = 1.0


class ValveLoopWorker:
    """
    Thread running the valve-loop host of one valve.

    Parameters
    ----------
    send : callable
        ``send(can.Message)``; the bus's owner sends it (thread-safe) and counts a failure
        (it must not raise).
    node_id, supply_node_id : int
        Node ids of the valve and its regulator (None: none).
    idle_ticks : int
        Ticks of each ``RUN`` while engaged and idle (0: none, a realtime valve).
    idle_rate_hz : float
        Most ticks per second of wall clock those RUNs give a lockstep valve (0: as fast as
        it runs; on a loaded host, a few emulators running flat out starve the rest).
    timeout_s : float
        Longest wait for each answer of the valve [s].
    retries : int
        Repeats of a lost download or upload.
    on_log : callable
        ``on_log(TrialLog)``, called from the worker thread.
    on_held : callable
        ``on_held(dp_init_pa, ticks)`` when a HOLD was met, from the worker thread.
    on_event : callable
        ``on_event(level, program_id, text, cause=None)`` for refusals and failures (level
        'warn' or 'error', 'info' for the first trial's HOLD refused NO_PROGRAM;
        ``program_id`` None if no program is concerned; ``cause`` the
        :class:`~poppet_valve_ros.valve_loop.blocks.TransferCause` of a refusal).

    Attributes
    ----------
    counts : collections.Counter
        Programs sent, trials logged, refusals by cause, failures by kind.

    """

    def __init__(self, send, node_id, supply_node_id, *, idle_ticks, timeout_s, retries,
                 on_log, on_event, on_held=None, idle_rate_hz=0.0):
        self._frames = queue.SimpleQueue()
        self._stop = threading.Event()
        self.host = ValveLoopHost(self._recv, send, node_id, supply_node_id,
                                  timeout_s=timeout_s, retries=retries, stop=self._stop)
        self.idle_ticks = int(idle_ticks)
        self.idle_period_s = idle_ticks / idle_rate_hz if idle_rate_hz > 0.0 else 0.0
        self._on_log, self._on_event = on_log, on_event
        self._on_held = on_held if on_held is not None else (lambda dp, ticks: None)
        self._lock = threading.Lock()
        self._job = None
        #: A lockstep valve idles by RUN orders (from engagement or resume to the next job).
        self._idle = False
        self._engage = None
        self._modes = collections.deque()
        self._thread = None
        self.counts = collections.Counter()

    # -- any thread --------------------------------------------------------------------

    def feed(self, message):
        """Queue a received frame for the worker (the reader thread calls this)."""
        self._frames.put(message)

    def submit(self, make_program):
        """
        Queue the next trial: ``make_program(boot_id) -> TrialProgram``.

        A program or HOLD still waiting is replaced (and reported superseded).
        """
        self._queue(('program', make_program))

    def request_hold(self, ticks):
        """Queue a HOLD of ``ticks`` ticks; ``on_held`` gets the valve's ``dP_init``."""
        self._queue(('hold', int(ticks)))

    def resume(self):
        """Let a lockstep valve idle again (RUN orders) until the next HOLD or program."""
        with self._lock:
            self._idle = True

    def _queue(self, job):
        with self._lock:
            old, self._job = self._job, job
        if old is not None:
            self.counts['superseded'] += 1
            self._on_event('warn', None, 'a trial %s that had not been sent yet was replaced '
                                         'by a newer request' % old[0])

    def request_engage(self, engage):
        """Ask for valve-loop mode (True) or DISABLE (False)."""
        with self._lock:
            self._engage = bool(engage)
            self._job = None if not engage else self._job

    def request_mode(self, mode):
        """Send one VALVE_COMMAND of ``mode`` (RESET_FAULT, DISABLE) from the worker."""
        self._modes.append(ValveMode(mode))

    @property
    def engaged(self):
        """Tell whether the worker keeps the valve in valve-loop mode."""
        return self.host.engaged

    def start(self):
        """Start the thread."""
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name='valve_loop_worker',
                                        daemon=True)
        self._thread.start()

    def stop(self, timeout_s=2.0):
        """Stop the thread (a trial in flight is abandoned)."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout_s)

    # -- the worker thread -------------------------------------------------------------

    def _recv(self, timeout):
        try:
            if timeout > 0.0:
                return self._frames.get(timeout=timeout)
            return self._frames.get_nowait()
        except queue.Empty:
            return None

    def _run(self):
        host = self.host
        while not self._stop.is_set():
            try:
                self._step(host)
            except HostStopped:
                return
            except ValveError as exc:     # one failed order never ends the worker
                self.counts['failures'] += 1
                self._on_event('error', None, '%s: %s' % (type(exc).__name__, exc))

    def _step(self, host):
        with self._lock:
            engage, self._engage = self._engage, None
            job, self._job = self._job, None
            if job is not None:
                self._idle = False
            idle = self._idle
        while self._modes:
            host.send_mode(self._modes.popleft())
        if engage is True and not host.engaged:
            host.engage()
            self.resume()
        elif engage is False:
            host.engaged = False
            host.send_mode(ValveMode.DISABLE)
        if host.engaged and host.state in (FirmwareState.SAFE, FirmwareState.FAULT):
            host.engaged = False
            self.counts['left_valve_loop'] += 1
            self._on_event('error', None, 'the valve left valve-loop mode (state %s): '
                                          'enable again' % host.state.name)
        if job is not None and not host.engaged:
            self.counts['refused_not_engaged'] += 1
            self._on_event('error', None, 'trial %s refused: the valve is not in '
                                          'valve-loop mode (valve/enable first)' % job[0])
        elif job is not None and job[0] == 'hold':
            self._run_hold(job[1])
        elif job is not None:
            self._run_job(job[1])
        elif host.engaged and self.idle_ticks and idle:
            self._idle_run(host)
        else:
            host.pump(IDLE_PUMP_S)

    def _run_hold(self, ticks):
        try:
            dp = self.host.hold(ticks)
        except TransferRefused as exc:
            self.counts['refused_' + exc.cause.name.lower()] += 1
            # NO_PROGRAM: the valve's first trial (no hold position yet); the controller
            # then sends the program at once.
            level = 'info' if exc.cause is TransferCause.NO_PROGRAM else 'error'
            self._on_event(level, None, 'trial not started: %s' % exc, cause=exc.cause)
            return
        except HostStopped:
            raise
        except (TransferError, ValveError) as exc:
            self.counts['failed'] += 1
            self._on_event('error', None, 'trial not started: HOLD failed: %s: %s' % (
                type(exc).__name__, exc))
            return
        self.counts['holds'] += 1
        self._on_held(dp, ticks)

    def _idle_run(self, host):
        """One RUN of ``idle_ticks``, paced to ``idle_rate_hz``; a lost answer is no fault."""
        started = time.monotonic()
        try:
            host.run(self.idle_ticks, timeout_s=IDLE_RUN_TIMEOUT_S)
        except ValveTimeoutError:
            self.counts['idle_runs_unanswered'] += 1   # its PARKED lost: the next RUN goes
        rest = self.idle_period_s - (time.monotonic() - started)
        if rest > 0.0:
            host.pump(rest)

    def _run_job(self, make_program):
        host = self.host
        program_id = None
        try:
            program = make_program(host.boot_id)
            program_id = program.program_id
            host.download(program)
            self.counts['programs'] += 1
            try:
                host.start(program_id)
            except ValveTimeoutError:     # the answer may be what was lost: the log tells
                self.counts['start_unanswered'] += 1
            log = host.wait_log(program_id)
        except TransferRefused as exc:
            self.counts['refused_' + exc.cause.name.lower()] += 1
            self._on_event('error', program_id, str(exc), cause=exc.cause)
            return
        except HostStopped:
            raise
        except (TransferError, ValveError, ValueError) as exc:
            self.counts['failed'] += 1
            self._on_event('error', program_id, 'trial program %s not run: %s: %s' % (
                program_id, type(exc).__name__, exc))
            return
        self.counts['logs'] += 1
        self._on_log(log)

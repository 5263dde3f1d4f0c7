"""
The bridge's valve-loop side: one thread that engages the valve and runs its trials.

In valve-loop mode the can_bridge node hands every frame its reader receives to
:meth:`ValveLoopWorker.feed`; the worker's thread keeps a
:class:`~poppet_valve_ros.valve_loop.host.ValveLoopHost` on them: it engages and
disengages the valve on request (VALVE_COMMAND is then sent by this thread only, so its
E2E counter has one owner), waits for the supply to settle after each new setpoint
(SETTLE), asks the valve for each trial's ``dP_init`` (HOLD: the valve holds a given number
of ticks and reports it), and sends each trial program it is given (download, START,
upload). A lockstep valve runs only for those orders and its trials, and parks otherwise
(at a trial's end: its settle runs with the next order): the ticks of a run are the
valve's own, the same whatever the host's wall clock did between two orders. Results and
refusals go to the callbacks. No ROS here.
"""

import collections
import queue
import threading

from poppet_valve_ros.can_codec import FirmwareState
from poppet_valve_ros.can_codec import ValveMode
from poppet_valve_ros.errors import ValveError
from poppet_valve_ros.valve_loop.blocks import TransferCause
from poppet_valve_ros.valve_loop.blocks import TransferError
from poppet_valve_ros.valve_loop.host import HostStopped
from poppet_valve_ros.valve_loop.host import TransferRefused
from poppet_valve_ros.valve_loop.host import ValveLoopHost

#: Wait of the idle worker between two looks at its requests [s].
IDLE_PUMP_S = 0.02
#: What :meth:`ValveLoopWorker._attempt` returns for an order that failed.
_FAILED = object()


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
    timeout_s : float
        Longest wait for each answer of the valve [s].
    retries : int
        Repeats of a lost download or upload.
    on_log : callable
        ``on_log(TrialLog)``, called from the worker thread.
    on_held : callable
        ``on_held(dp_init_pa, ticks)`` when a HOLD was met, from the worker thread.
    on_settled : callable
        ``on_settled(setpoint_pa, seconds)`` when a SETTLE was met (``seconds`` of the
        valve's clock it took), from the worker thread.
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

    def __init__(self, send, node_id, supply_node_id, *, timeout_s, retries, on_log,
                 on_event, on_held=None, on_settled=None, settle_timeout_s=120.0):
        self._frames = queue.SimpleQueue()
        self._stop = threading.Event()
        self.host = ValveLoopHost(self._recv, send, node_id, supply_node_id,
                                  timeout_s=timeout_s, retries=retries, stop=self._stop)
        self._on_log, self._on_event = on_log, on_event
        self._on_held = on_held if on_held is not None else (lambda dp, ticks: None)
        self._on_settled = on_settled if on_settled is not None else (lambda p, s: None)
        self.settle_timeout_s = float(settle_timeout_s)
        self._lock = threading.Lock()
        self._job = None
        self._settle = None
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

    def request_settle(self, setpoint_pa, tolerance_pa, time_s):
        """
        Queue a SETTLE: wait for the supply to stay near ``setpoint_pa`` [Pa].

        Within ``tolerance_pa`` [Pa] for ``time_s`` [s]; it goes before the next HOLD or
        program, and a newer request replaces one not yet sent.
        """
        with self._lock:
            self._settle = (float(setpoint_pa), float(tolerance_pa), float(time_s))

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
            if not engage:
                self._job = self._settle = None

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
        while self._modes:
            host.send_mode(self._modes.popleft())
        if engage is True and not host.engaged:
            host.engage()
        elif engage is False:
            host.engaged = False
            host.send_mode(ValveMode.DISABLE)
        if host.engaged and host.state in (FirmwareState.SAFE, FirmwareState.FAULT):
            host.engaged = False
            self.counts['left_valve_loop'] += 1
            self._on_event('error', None, 'the valve left valve-loop mode (state %s): '
                                          'enable again' % host.state.name)
        with self._lock:       # a SETTLE first (it waits for engagement), then a job
            settle = job = None
            if self._settle is not None and host.engaged:
                settle, self._settle = self._settle, None
            else:
                job, self._job = self._job, None
        if settle is not None:
            self._run_settle(*settle)
        elif job is not None and not host.engaged:
            self.counts['refused_not_engaged'] += 1
            self._on_event('error', None, 'trial %s refused: the valve is not in '
                                          'valve-loop mode (valve/enable first)' % job[0])
        elif job is not None and job[0] == 'hold':
            self._run_hold(job[1])
        elif job is not None:
            self._run_job(job[1])
        else:
            host.pump(IDLE_PUMP_S)

    def _run_settle(self, setpoint_pa, tolerance_pa, time_s):
        try:
            took_s = self.host.settle(tolerance_pa, time_s, self.settle_timeout_s)
        except HostStopped:
            raise
        except (TransferError, ValveError, ValueError) as exc:
            self.counts['settle_failed'] += 1
            self._on_event('error', None, 'supply at %.0f Pa not settled: %s: %s' % (
                setpoint_pa, type(exc).__name__, exc))
            return
        self.counts['settles'] += 1
        self._on_settled(setpoint_pa, took_s)

    def _run_hold(self, ticks):
        dp = self._attempt(lambda: self.host.hold(ticks), 'trial not started: HOLD failed',
                           refused_prefix='trial not started: ',
                           # NO_PROGRAM: the valve's first trial (no hold position yet);
                           # the controller then sends the program at once.
                           expected=(TransferCause.NO_PROGRAM,))
        if dp is not _FAILED:
            self.counts['holds'] += 1
            self._on_held(dp, ticks)

    def _run_job(self, make_program):
        host = self.host
        named = [None]                   # the program id, once the program is made

        def run():
            program = make_program(host.boot_id)
            named[0] = program.program_id
            host.download(program)
            self.counts['programs'] += 1
            host.start(program.program_id)
            return host.wait_log(program.program_id)
        log = self._attempt(run, 'trial program %s not run', program_id=lambda: named[0])
        if log is not _FAILED:
            self.counts['logs'] += 1
            self._on_log(log)

    def _attempt(self, run, failed, program_id=lambda: None, refused_prefix='',
                 expected=()):
        """
        Return ``run()``, or _FAILED once its failure is counted and published.

        A refusal is counted by its cause (published at level info for a cause in
        ``expected``), any other failure as ``failed``; ``failed`` is the text (with ``%s``
        for the program id, if any). HostStopped goes through: the worker ends.
        """
        try:
            return run()
        except HostStopped:
            raise
        except TransferRefused as exc:
            self.counts['refused_' + exc.cause.name.lower()] += 1
            level = 'info' if exc.cause in expected else 'error'
            self._on_event(level, program_id(), refused_prefix + str(exc), cause=exc.cause)
        except (TransferError, ValveError, ValueError) as exc:
            self.counts['failed'] += 1
            text = failed % program_id() if '%s' in failed else failed
            self._on_event('error', program_id(), '%s: %s: %s' % (
                text, type(exc).__name__, exc))
        return _FAILED

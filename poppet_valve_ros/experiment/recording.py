"""
Record the run's topics to an MCAP file that Foxglove and PlotJuggler open.

The recorder is a ROS process of its own (``python -m poppet_valve_ros.experiment.recording
FILE``), so the per-tick topics cost the stack no time in its process: it subscribes with
``raw=True`` and writes each message's CDR bytes as they came (no deserialisation), on the
``ros2`` profile with ``ros2msg`` schemas, the layout ``mcap_ros2.writer.Writer`` produces
(that writer serialises Python objects itself, which the raw bytes make unnecessary).

Schemas come from the ``.msg`` files the ``ros-jazzy-*`` wheels install under
``<prefix>/share/<package>/msg/`` (e.g. ``sensor_msgs/msg/JointState.msg``), with their
dependencies appended in the ros2msg form (a line of 80 ``=``, ``MSG: pkg/Type``, the
definition), as rosbag2 writes them.

The trial records are what a recording exists for, and one published before the controller's
participant matched the recorder's reader would be gone: ``controller/trial`` is published
transient local (a history of ``qos_depth`` records), and the recorder subscribes to it
transient local, so a record published before the match is delivered on it. It prints
``TRIALS n`` after writing the n-th record: :class:`RecorderProcess` waits for the count the
run saw before the stack (and with it the controller's history) goes away.
"""

import os
import re
import signal
import sys
import time

#: On SIGTERM the recorder keeps writing until no message came for this long [s] (what was
#: in flight when the run ended), at most DRAIN_LIMIT_S; SIGINT stops it at once.
DRAIN_QUIET_S = 0.5
DRAIN_LIMIT_S = 10.0
#: Topic -> ROS type of everything the run records.
TOPICS = {
    'valve/state': 'sensor_msgs/msg/JointState',
    'valve/current_command': 'sensor_msgs/msg/JointState',
    'valve/upstream_pressure': 'sensor_msgs/msg/FluidPressure',
    'supply/pressure': 'sensor_msgs/msg/FluidPressure',
    'supply/setpoint': 'sensor_msgs/msg/FluidPressure',
    'controller/reference': 'sensor_msgs/msg/JointState',
    'controller/tracking_error': 'sensor_msgs/msg/JointState',
    'controller/trial': 'std_msgs/msg/Float64MultiArray',
    'controller/trial_rmse': 'std_msgs/msg/Float64',
    '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
}
#: The topic of the trial records (published and recorded transient local).
TRIAL_TOPIC = 'controller/trial'
_PRIMITIVES = {'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16',
               'uint16', 'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring'}


def _share_dirs():
    dirs = [os.path.join(sys.prefix, 'share')]
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if prefix:
            dirs.append(os.path.join(prefix, 'share'))
    return dirs


def msg_file_text(type_name):
    """
    Return the text of the ``.msg`` file of ``pkg/msg/Type`` (or ``pkg/Type``).

    Raises
    ------
    FileNotFoundError
        When no installed package holds it.

    """
    pkg, _, name = _split(type_name)
    for share in _share_dirs():
        path = os.path.join(share, pkg, 'msg', name + '.msg')
        if os.path.isfile(path):
            with open(path, encoding='utf-8') as stream:
                return stream.read()
    raise FileNotFoundError(f'no {pkg}/msg/{name}.msg under {", ".join(_share_dirs())}')


def _split(type_name):
    parts = type_name.split('/')
    if len(parts) == 3:
        return parts[0], parts[1], parts[2]
    if len(parts) == 2:
        return parts[0], 'msg', parts[1]
    raise ValueError(f'not a message type: {type_name!r}')


def _dependencies(text, pkg):
    deps = []
    for line in text.splitlines():
        line = line.split('#', 1)[0].strip()
        if not line:
            continue
        base = re.split(r'[\[<]', line.split()[0], 1)[0]
        if base in _PRIMITIVES or '=' in line.split()[0]:
            continue
        deps.append(base if '/' in base else f'{pkg}/{base}')
    return deps


def message_definition(type_name):
    """Return the ros2msg schema text of a type: its definition, then each dependency."""
    pkg, _, name = _split(type_name)
    text = msg_file_text(type_name)
    out, seen, todo = [text.rstrip('\n')], set(), _dependencies(text, pkg)
    while todo:
        dep = todo.pop(0)
        if dep in seen:
            continue
        seen.add(dep)
        dep_pkg, _, dep_name = _split(dep)
        dep_text = msg_file_text(dep)
        out += ['=' * 80, f'MSG: {dep_pkg}/{dep_name}', dep_text.rstrip('\n')]
        todo += _dependencies(dep_text, dep_pkg)
    return '\n'.join(out) + '\n'


class McapRecorder:
    """
    An MCAP file of raw CDR messages on ros2msg schemas.

    Parameters
    ----------
    path : str
        File to write.
    topics : dict
        Topic -> type (``pkg/msg/Type``).

    """

    def __init__(self, path, topics):
        from mcap.writer import CompressionType
        from mcap.writer import Writer
        self._stream = open(path, 'wb')
        self._writer = Writer(self._stream, compression=CompressionType.ZSTD)
        self._writer.start(profile='ros2', library='poppet_valve_ros recorder')
        schemas, self.channels, self.counts = {}, {}, {}
        for topic, type_name in topics.items():
            if type_name not in schemas:
                schemas[type_name] = self._writer.register_schema(
                    name=type_name, encoding='ros2msg',
                    data=message_definition(type_name).encode())
            self.channels[topic] = self._writer.register_channel(
                topic=topic if topic.startswith('/') else '/' + topic,
                message_encoding='cdr', schema_id=schemas[type_name])
            self.counts[topic] = 0

    def write(self, topic, data, log_time_ns=None):
        """Write one serialised (CDR) message of ``topic``."""
        now = time.time_ns() if log_time_ns is None else log_time_ns
        self._writer.add_message(channel_id=self.channels[topic], log_time=now, data=data,
                                 publish_time=now, sequence=self.counts[topic])
        self.counts[topic] += 1

    def close(self):
        """Finish the file (summary, index) and close it; safe to call twice."""
        if self._stream is not None:
            self._writer.finish()
            self._stream.close()
            self._stream = None


def _type_class(type_name):
    import importlib
    pkg, sub, name = _split(type_name)
    return getattr(importlib.import_module(f'{pkg}.{sub}'), name)


def _sigterm(signum, frame):
    raise KeyboardInterrupt


def record(path, topics=None):
    """Subscribe to ``topics`` (raw) and write them to ``path`` until SIGINT/SIGTERM."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy
    from rclpy.qos import QoSProfile
    topics = dict(TOPICS if topics is None else topics)
    rclpy.init()
    recorder = McapRecorder(path, topics)
    node = rclpy.create_node('recorder')
    qos = QoSProfile(depth=1000)
    history = QoSProfile(depth=1000, durability=DurabilityPolicy.TRANSIENT_LOCAL)

    def write_trial(data):
        recorder.write(TRIAL_TOPIC, data)
        print(f'TRIALS {recorder.counts[TRIAL_TOPIC]}', flush=True)

    for topic, type_name in topics.items():
        if topic == TRIAL_TOPIC:
            node.create_subscription(_type_class(type_name), topic, write_trial, history,
                                     raw=True)
        else:
            node.create_subscription(_type_class(type_name), topic,
                                     lambda data, t=topic: recorder.write(t, data), qos,
                                     raw=True)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    signal.signal(signal.SIGTERM, _sigterm)
    print('RECORDING', path, flush=True)
    try:
        while rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    except KeyboardInterrupt:       # SIGTERM (the experiment's stop): context still up
        _drain(executor, recorder)
    except ExternalShutdownException:   # SIGINT: rclpy shut the context down
        pass
    finally:
        recorder.close()
        node.destroy_node()
        rclpy.try_shutdown()
    print('RECORDED ' + ' '.join(f'{t}={n}' for t, n in recorder.counts.items()), flush=True)
    return 0


def _drain(executor, recorder, quiet_s=DRAIN_QUIET_S, limit_s=DRAIN_LIMIT_S):
    """Write what is still in flight: spin until no message came for ``quiet_s``."""
    deadline = time.monotonic() + limit_s
    last, quiet_since = sum(recorder.counts.values()), time.monotonic()
    while time.monotonic() < deadline:
        try:
            executor.spin_once(timeout_sec=0.02)
        except Exception:       # the context went away: nothing more to write
            return
        total = sum(recorder.counts.values())
        if total != last:
            last, quiet_since = total, time.monotonic()
        elif time.monotonic() - quiet_since >= quiet_s:
            return


class RecorderProcess:
    """
    The recorder as a process of its own: start it, wait for the trials, stop it.

    A thread reads its standard output (``RECORDING``, ``TRIALS n``, ``RECORDED ...``).

    Parameters
    ----------
    path : str
        The MCAP file to write.
    start_timeout : float, optional
        How long :meth:`start` waits for the recorder's subscriptions [s].

    """

    def __init__(self, path, start_timeout=30.0):
        self.path = path
        self.start_timeout = start_timeout
        self.proc = None
        #: Trial records written so far (from its ``TRIALS`` lines).
        self.trials = 0
        #: Topic -> messages written, from its last line (None until it stopped).
        self.counts = None
        self._recording = False
        self._changed = None
        self._reader = None

    def start(self):
        """Start the recorder; return True once it subscribed, False if it did not start."""
        import subprocess
        import threading
        from poppet_valve_ros.launcher import ros_environment
        from poppet_valve_ros.launcher import spawn_ros_process
        self._changed = threading.Condition()
        self.proc = spawn_ros_process(
            [sys.executable, '-m', 'poppet_valve_ros.experiment.recording', self.path],
            ros_environment(), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL, text=True, start_new_session=True)
        self._reader = threading.Thread(target=self._read, name='recorder-stdout', daemon=True)
        self._reader.start()
        if self._wait(lambda: self._recording or self.proc.poll() is not None,
                      self.start_timeout) and self._recording:
            return True
        self.proc.kill()
        self.proc.wait()
        self._reader.join()
        self.proc = None
        return False

    def wait_for_trials(self, count, timeout=30.0):
        """Wait until the recorder wrote ``count`` trial records; return whether it did."""
        return self.proc is not None and self._wait(
            lambda: self.trials >= count or self.proc.poll() is not None, timeout) \
            and self.trials >= count

    def stop(self, timeout=30.0):
        """SIGTERM (it writes what is in flight, then closes the file); return the counts."""
        import subprocess
        if self.proc is None:
            return None
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._reader.join()
        self.proc = None
        return self.counts if self.counts is not None else {}

    def _wait(self, done, timeout):
        with self._changed:
            return self._changed.wait_for(done, timeout)

    def _read(self):
        for line in self.proc.stdout:
            with self._changed:
                if line.startswith('RECORDING'):
                    self._recording = True
                elif line.startswith('TRIALS '):
                    self.trials = int(line.split()[1])
                elif line.startswith('RECORDED'):
                    self.counts = {}
                    for item in line.split()[1:]:
                        topic, _, n = item.rpartition('=')
                        self.counts[topic] = int(n)
                self._changed.notify_all()
        self.proc.stdout.close()
        with self._changed:
            self._changed.notify_all()


def main(argv=None):
    """Run the recorder: ``python -m poppet_valve_ros.experiment.recording FILE``."""
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1 or argv[0].startswith('-'):
        print('usage: python -m poppet_valve_ros.experiment.recording FILE.mcap',
              file=sys.stderr)
        return 2
    from poppet_valve_ros.launcher import watch_parent
    watch_parent()          # end with the experiment that started it
    return record(argv[0])


if __name__ == '__main__':
    sys.exit(main())

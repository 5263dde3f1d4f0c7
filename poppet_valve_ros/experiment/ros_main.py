"""
``experiment`` without ``--offline``: the run through ROS and CAN, its outputs and timing.

Writes ``results.json`` (the offline schema plus ``transport``, ``rate``, ``phases_s``,
``offline``, ``offline_seeds`` (seed and rows of each run at ``--offline-seeds``),
``comparison`` and ``completed``), ``report.md`` (the offline report's sections for this run,
then this run beside the offline run at the same rate and seed and the paper, rows
differing by more than 15 % flagged, and with ``--offline-seeds`` the offline runs' range
over those seeds too), the PNG figures (``offline/`` holds the offline
run's), and ``run.mcap`` (the run's topics). Ctrl-C (or SIGTERM) stops the stack cleanly
and writes what finished, marked ``"completed": false``.
"""

import dataclasses
import os
import signal
import sys
import time

from poppet_valve_ros.errors import ValveError

#: Default lockstep rate through ROS [Hz] (doc/results.md: why 2 kHz fits the time budget).
DEFAULT_ROS_RATE_HZ = 2_000.0
#: Default rate of a valve-loop run: the paper's (the valve's own loop) [Hz].
VALVE_LOOP_RATE_HZ = 16_000.0
#: ILC updates per table pressure through ROS (learning converges in 2-4; doc/results.md).
DEFAULT_ROS_ITERATIONS = 4
#: Trials averaged per evaluated row through ROS.
DEFAULT_ROS_EVAL_TRIALS = 2
DEFAULT_CHANNELS = {'socketcan': 'vcan0', 'udp_multicast': '239.74.163.2'}


#: Environment variable set on the copy of the command re-executed inside a namespace.
_REEXEC_MARK = 'POPPET_VALVE_EXPERIMENT_IN_NETNS'


def valve_loop_flow(loop, sample_rate_hz):
    """
    Return the ``ExperimentConfig`` fields of the flow readings a run's records carry.

    In valve-loop mode a trial's log brings back the flow sensor's reading of every
    ``LOG_FLOW_TICKS`` ticks (every tick), so the offline run beside it keeps the same
    readings; in the host loop the 10 ms of VALVE_FLOW on the bus (the default).
    """
    if loop != 'valve':
        return {}
    from poppet_valve_ros.valve_loop.blocks import LOG_FLOW_TICKS
    return {'flow_period_s': LOG_FLOW_TICKS / sample_rate_hz}


def _sigterm(signum, frame):
    raise KeyboardInterrupt


def _reexec_in_netns(argv):
    """Run this command again inside a private network namespace made for it."""
    from poppet_valve_ros.launcher import NetNamespace
    from poppet_valve_ros.launcher import ros_environment
    if os.environ.get(_REEXEC_MARK):
        # Already re-executed once and still not in a loopback-only namespace: never loop.
        print('experiment: the private network namespace made for udp_multicast shows '
              'interfaces other than lo; refusing to run', file=sys.stderr)
        return 2
    reason = NetNamespace.unavailable_reason()
    if reason:
        print(f'experiment: udp_multicast needs a private network namespace: {reason}',
              file=sys.stderr)
        return 2
    with NetNamespace() as ns:
        env = dict(ros_environment(), **{_REEXEC_MARK: '1'})
        proc = ns.popen([sys.executable, '-m', 'poppet_valve_ros.experiment.experiment']
                        + list(argv), env=env, start_new_session=False)
        while True:
            try:
                return proc.wait()
            except KeyboardInterrupt:  # the child got SIGINT too (same process group)
                continue


def _progress_bar(total, enabled):
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is in requirements.txt
        return None
    return tqdm(total=total, unit='step', file=sys.stderr, dynamic_ncols=True)


def main_ros(args, argv):
    """Run the experiment through ROS (``args`` parsed, ``argv`` for the report)."""
    from poppet_valve_ros.launcher import ros_environment
    from poppet_valve_ros.experiment import stack as stack_mod
    os.environ.update(ros_environment())  # LOCALHOST discovery, a domain id, for us too
    interface = args.interface
    if interface == 'udp_multicast' and not stack_mod.in_private_netns():
        return _reexec_in_netns(argv)
    from poppet_valve_ros.experiment.experiment import grow_pressures
    from poppet_valve_ros.experiment.experiment import reference_specs
    from poppet_valve_ros.experiment.experiment import table_pressures
    from poppet_valve_ros.experiment.experiment import training
    from poppet_valve_ros.experiment.figures import write_figures
    from poppet_valve_ros.experiment.offline import ExperimentConfig
    from poppet_valve_ros.experiment.offline import run_offline
    from poppet_valve_ros.experiment.report import render_markdown
    from poppet_valve_ros.experiment.report import write_json
    from poppet_valve_ros.experiment import ros_run
    from poppet_valve_ros.experiment.recording import RecorderProcess
    from poppet_valve_ros.valve_model.params import ValveParams
    try:
        params = ValveParams.from_yaml(args.config) if args.config else ValveParams()
        rate = args.rate or (VALVE_LOOP_RATE_HZ if args.loop == 'valve'
                             else DEFAULT_ROS_RATE_HZ)
        config = ExperimentConfig(iterations=DEFAULT_ROS_ITERATIONS if args.iterations is None
                                  else args.iterations,
                                  eval_trials=DEFAULT_ROS_EVAL_TRIALS if args.eval_trials is None
                                  else args.eval_trials,
                                  eval_pressures_mpa=tuple(args.eval_pressures),
                                  seed=args.seed, params=params,
                                  sample_rate_hz=rate,
                                  **valve_loop_flow(args.loop, rate),
                                  references=reference_specs(args, ()),
                                  grow_pressures_mpa=grow_pressures(args, ()),
                                  **table_pressures(args), **training(args))
        ros_run.check_runs_through_ros(config)
    except ValveError as exc:
        print(f'experiment: {exc}', file=sys.stderr)
        return 2
    if args.config and interface != 'virtual':
        print('experiment: --config applies to the embedded run only (valve_sim processes '
              'take their own --config)', file=sys.stderr)
        return 2
    channel = args.channel or DEFAULT_CHANNELS.get(interface)
    out = args.output
    os.makedirs(out, exist_ok=True)
    command = 'experiment ' + ' '.join(argv)
    previous = signal.signal(signal.SIGTERM, _sigterm)
    phases, offline, others = {}, None, []
    state = ros_run.new_state()
    bar = _progress_bar(ros_run.n_progress_steps(config), not args.no_progress)

    def progress(phase, j, rmse, outcome):
        text = f'{phase} #{j} {rmse:.4f} mm'
        if bar is not None:
            bar.set_description(text, refresh=False)
            bar.update(1)
        else:
            print(text, file=sys.stderr)

    def make_stack():
        if interface == 'virtual':
            return stack_mod.EmbeddedStack(config, recorder=recorder is not None,
                                           loop=args.loop)
        return stack_mod.ProcessStack(config, interface, channel, log_dir=out,
                                      recorder=recorder is not None, loop=args.loop)

    started = time.perf_counter()
    code, error, recorder = 0, None, None
    mcap_path = os.path.join(out, 'run.mcap')

    def wait_for_recorder(n_trials):
        if recorder is not None and not recorder.wait_for_trials(n_trials):
            print(f'experiment: the MCAP recorder wrote {recorder.trials} of the run\'s '
                  f'{n_trials} trial records', file=sys.stderr)

    try:
        if not args.no_record:
            recorder = RecorderProcess(mcap_path)
            if not recorder.start():
                print('experiment: the MCAP recorder did not start; no run.mcap',
                      file=sys.stderr)
                recorder = None
        ros_run.run_through_stack(config, make_stack, state, progress, wait_for_recorder)
    except KeyboardInterrupt:
        code, error = 130, 'interrupted (Ctrl-C): partial results'
    except ValveError as exc:
        code, error = 1, f'run failed: {exc}'
    finally:
        counts = None if recorder is None else recorder.stop()
        signal.signal(signal.SIGTERM, previous)
        if bar is not None:
            bar.close()
    phases.update(state['phases'])
    if error:
        print(f'experiment: {error}', file=sys.stderr)
    if not args.no_offline and code == 0:
        t = time.perf_counter()
        off_run = run_offline(config)
        offline = off_run['results']
        phases['offline_s'] = time.perf_counter() - t
        t = time.perf_counter()
        others = [dict(run_offline(dataclasses.replace(config, seed=seed))['results'],
                       seed=seed) for seed in args.offline_seeds]
        if others:
            phases['offline_seeds_s'] = time.perf_counter() - t
        if not args.no_figures:
            os.makedirs(os.path.join(out, 'offline'), exist_ok=True)
            write_figures(off_run, os.path.join(out, 'offline'))
    t = time.perf_counter()
    run = ros_run.as_run(config, state)
    results = run['results']
    results.update({'transport': state['transport'], 'rate': config.sample_rate_hz,
                    'interface': interface, 'channel': channel if interface != 'virtual'
                    else None, 'completed': state['completed'], 'offline': offline,
                    'comparison': ros_run.compare_rows(results, offline, others=others)
                    if offline else [],
                    'offline_seeds': [{'seed': o['seed'], 'rows': o['rows']} for o in others],
                    'mcap': None if counts is None else {'path': mcap_path,
                                                         'messages': counts}})
    figures = []
    if not args.no_figures and state['table'] is not None and state['examples']:
        figures = write_figures(run, out)
    phases['report_s'] = time.perf_counter() - t
    elapsed = time.perf_counter() - started
    phases['total_s'] = elapsed
    results['phases_s'] = phases
    results['elapsed_s'] = elapsed
    write_json(os.path.join(out, 'results.json'), results)
    text = render_markdown(results, command, elapsed, figures) if results['learning'] \
        else f'# Reproduction through ROS\n\nMade by `{command}`: nothing finished.\n'
    text += '\n' + ros_run.render_comparison(results, offline, phases, state['transport'],
                                             others)
    with open(os.path.join(out, 'report.md'), 'w', encoding='utf-8') as stream:
        stream.write(text)
    bench = ', '.join(f'{k[:-2]} {v:.1f} s' for k, v in phases.items())
    print(f'experiment: benchmark: {bench}', file=sys.stderr)
    print(f'experiment: {"done" if code == 0 else "stopped"} in {elapsed:.1f} s; results in '
          f'{os.path.abspath(out)}/ (results.json, report.md'
          + (', fig*.png' if figures else '') + (', run.mcap' if counts is not None else '')
          + ')', file=sys.stderr)
    return code

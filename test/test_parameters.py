"""
The parameter specs of the nodes: declared values, refused typos, ``ros2 param dump``.

``ros2 param dump`` is reproduced with the service calls it makes (``list_parameters``,
then ``get_parameters`` of every name, written as ``{node: {ros__parameters: ...}}``
nested by the dots, with PyYAML); the file is loaded back through ``--params-file`` into
a new node in a context of its own.
"""

import os
import sysconfig

import numpy as np
from poppet_valve_ros.controllers.pid import PidGains
from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.testing.rig import call_service
from poppet_valve_ros.testing.rig import run_ros_process
import pytest
import yaml

rclpy = pytest.importorskip('rclpy')

from poppet_valve_ros.nodes import _messages  # noqa: E402,I100 (needs rclpy)
from poppet_valve_ros.nodes import can_bridge  # noqa: E402
from poppet_valve_ros.nodes import controller as controller_module  # noqa: E402
from poppet_valve_ros.nodes import ilc as ilc_module  # noqa: E402
from poppet_valve_ros.nodes.controller import Controller  # noqa: E402
from poppet_valve_ros.nodes.ilc import Ilc  # noqa: E402
from poppet_valve_ros.nodes.parameters import Param  # noqa: E402
from rcl_interfaces.srv import GetParameters  # noqa: E402
from rcl_interfaces.srv import ListParameters  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.parameter import parameter_value_to_python  # noqa: E402
from test_ilc_node import _record  # noqa: E402

pytestmark = pytest.mark.ros

CONFIG = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'config')
#: node module -> (parameter file in config/, its node key).
SPECS = {'can_bridge': (can_bridge.PARAMETERS, 'can_bridge.yaml'),
         'controller': (controller_module.PARAMETERS, 'controller.yaml'),
         'ilc': (ilc_module.PARAMETERS, 'ilc.yaml')}
#: Wall time a node process gets to refuse its parameters and exit [s] (a hang guard).
EXIT_TIMEOUT = 60.0
#: Wall time a service answer gets in one process [s].
SERVICE_TIMEOUT = 10.0
COLUMNS = ('Parameter', 'Type', 'Default', 'Unit', 'Range', 'Run time changeable',
           'Description')


# -- the specs --------------------------------------------------------------------------

@pytest.mark.parametrize('node', sorted(SPECS))
def test_markdown_table_has_a_row_per_parameter(node):
    spec = SPECS[node][0]
    lines = spec.markdown_table().splitlines()
    assert [c.strip() for c in lines[0].strip('|').split('|')] == list(COLUMNS)
    rows = {}
    for line in lines[2:]:
        cells = [c.strip() for c in line.strip('|').split(' | ')]
        assert len(cells) == len(COLUMNS), line
        rows[cells[0].strip('`')] = cells
    assert list(rows) == list(spec)
    for name, cells in rows.items():
        param = spec[name]
        assert cells[1] == param.type and cells[3] == param.unit
        assert cells[5] == ('yes' if param.runtime else 'no')


def test_gain_defaults_have_one_home():
    spec, gains = controller_module.PARAMETERS, PidGains()
    assert [spec[n].default for n in ('kp', 'ki', 'kd', 'td')] == \
        [gains.kp, gains.ki, gains.kd, gains.td]
    assert not {'kp', 'ki', 'kd', 'td'} & set(ilc_module.PARAMETERS)


@pytest.mark.parametrize('value, words', [
    (float('nan'), ('kp', 'nan', 'not finite')),
    (-1.0, ('kp', '-1.0', 'out of range')),
    (5, ('kp', '5', 'not a double')),
])
def test_param_check_names_parameter_and_value(value, words):
    reason = controller_module.PARAMETERS['kp'].check(value)
    print(reason)
    assert reason is not None and all(w in reason for w in words)


def test_param_check_arrays_and_choices():
    rows = controller_module.PARAMETERS['table.rows']
    assert rows.check([0.0, 1.0]) is None
    assert 'index 1' in rows.check([0.0, float('inf'), 0.0])
    assert 'not a list' in rows.check(1.0)
    reference = controller_module.PARAMETERS['reference.type']
    assert reference.check('ramp') is None and 'not one of' in reference.check('sine')
    with pytest.raises(ValveConfigError, match='out of range'):
        Param('x', 'double', 3.0, 'x', range=(0.0, 1.0))
    with pytest.raises(ValveConfigError, match='runtime'):
        Param('x', 'double_array', [], 'x')


def _flatten(tree, prefix=''):
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(_flatten(value, prefix + key + '.'))
        else:
            out[prefix + key] = value
    return out


@pytest.mark.parametrize('node', sorted(SPECS))
def test_config_file_matches_the_spec(node):
    """Every key declared, of its type, in range; a value other than the default says why."""
    spec, file_name = SPECS[node]
    path = os.path.join(CONFIG, file_name)
    with open(path, encoding='utf-8') as stream:
        text = stream.read()
    values = _flatten(yaml.safe_load(text)['/**/' + node]['ros__parameters'])
    unknown = spec.unknown_reason(values, node)
    assert unknown is None, unknown
    for name, value in values.items():
        reason = spec[name].check(value)
        assert reason is None, f'{file_name}: {reason}'
    assert spec.validate(dict(spec.defaults(), **values)) is None
    lines = text.splitlines()
    for name, value in values.items():
        if value == spec[name].default:
            continue
        leaf = name.split('.')[-1]
        at = next(i for i, line in enumerate(lines) if line.strip().startswith(leaf + ':'))
        said = '#' in lines[at] or '#' in lines[at + 1]
        assert said, f'{file_name}: {name}: {value!r} differs from the default ' \
                     f'{spec[name].default!r} without a comment saying why'


# -- overrides the node does not declare -------------------------------------------------

def _run(argv):
    try:
        status, out, err = run_ros_process(argv, EXIT_TIMEOUT)
    except TimeoutError as error:
        pytest.fail(str(error))
    return status, out + err


@pytest.mark.parametrize('node, typo, meant', [
    ('controller', 'kq', 'kp'), ('can_bridge', 'node_idd', 'node_id'),
    ('ilc', 'patiense', 'patience')])
def test_typo_on_the_command_line_refused(node, typo, meant):
    script = os.path.join(sysconfig.get_path('scripts'), node)
    status, text = _run([script, '--ros-args', '-p', f'{typo}:=5.0'])
    print(text)
    assert status != 0
    assert f"unknown parameter '{typo}'" in text and f"did you mean '{meant}'" in text


@pytest.mark.parametrize('node, typo, meant', [
    ('controller', 'kpp', 'kp'), ('can_bridge', 'tick_rat', 'tick_rate'),
    ('ilc', 'table.pressure_pa', 'table.pressures_pa')])
def test_unknown_key_in_params_file_refused(tmp_path, node, typo, meant):
    path = str(tmp_path / 'params.yaml')
    with open(os.path.join(CONFIG, SPECS[node][1]), encoding='utf-8') as stream:
        content = yaml.safe_load(stream)
    tree, *parents = typo.split('.')[::-1]
    branch = content['/**/' + node]['ros__parameters']
    for part in reversed(parents):
        branch = branch.setdefault(part, {})
    branch[tree] = 5.0
    with open(path, 'w', encoding='utf-8') as stream:
        yaml.safe_dump(content, stream)
    script = os.path.join(sysconfig.get_path('scripts'), node)
    status, text = _run([script, '--ros-args', '--params-file', path])
    print(text)
    assert status != 0
    assert f"unknown parameter '{typo}'" in text and f"did you mean '{meant}'" in text


def test_rclpy_own_overrides_allowed_and_mistyped_refused(context):
    node = Controller(context=context, parameter_overrides=[
        Parameter('use_sim_time', value=False),
        Parameter('qos_overrides./parameter_events.publisher.depth', value=1000)])
    node.destroy_node()
    with pytest.raises(ValveConfigError, match='kp=5 has the wrong type INTEGER'):
        Controller(context=context, namespace='mistyped',
                   parameter_overrides=[Parameter('kp', value=5)])


# -- ros2 param dump round trip ---------------------------------------------------------

def dump(context, node):
    """Return the YAML text ``ros2 param dump /<node>`` writes (its service calls)."""
    node_name = node.get_name()
    client_node = rclpy.create_node('param_dump', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(client_node)
    executor.add_node(node)         # its parameter services answer on this executor
    try:
        def call(service_type, name, request):
            return call_service(client_node, service_type, name, request, SERVICE_TIMEOUT,
                                executor)

        names = sorted(call(ListParameters, f'/{node_name}/list_parameters',
                            ListParameters.Request()).result.names)
        values = call(GetParameters, f'/{node_name}/get_parameters',
                      GetParameters.Request(names=names)).values
        # rclpy 7.1.6 answers the whole request with nothing when a name has no value.
        assert len(values) == len(names), f'get_parameters answered {len(values)} of ' \
                                          f'{len(names)} names'
        tree = {}
        for name, value in zip(names, values):
            value = parameter_value_to_python(value)
            if not isinstance(value, (bool, int, float, str)):
                value = list(value)
            branch = tree
            *path, leaf = name.split('.')
            for part in path:
                branch = branch.setdefault(part, {})
            branch[leaf] = value
        return yaml.dump({node_name: {'ros__parameters': tree}}, default_flow_style=False)
    finally:
        executor.remove_node(node)
        executor.shutdown()
        client_node.destroy_node()


def _in_new_context(path, factory, probe):
    """
    Build a node from ``--params-file path`` in a context of its own.

    Returns its parameter values and ``probe(node)``.
    """
    ctx = rclpy.Context()
    ctx.init(args=['--ros-args', '--params-file', path])
    try:
        node = factory(ctx)
        try:
            values = {name: node.get_parameter(name).value for name in node._parameters}
            return values, probe(node)
        finally:
            node.destroy_node()
    finally:
        ctx.try_shutdown()


def _same(a, b):
    if isinstance(a, (bool, int, float, str)):
        return type(a) is type(b) and a == b
    return np.array_equal(np.asarray(a, dtype=float), np.asarray(b, dtype=float))


def test_dump_round_trips_the_controller_table(context, tmp_path):
    rng = np.random.default_rng(20240607)
    pressures = [0.0, 100_000.0, 250_000.0]
    rows = rng.uniform(-1.5, 1.5, (3, 3200))
    rows[0, :3] = (1e-05, -2e-17, 1.0)           # spellings YAML 1.1 readers trip on
    ctl = Controller(context=context)
    try:
        fresh = dump(context, ctl)
        result = ctl.set_parameters_atomically([
            Parameter('table.pressures_pa', Parameter.Type.DOUBLE_ARRAY, pressures),
            Parameter('table.rows', Parameter.Type.DOUBLE_ARRAY, rows.reshape(-1).tolist()),
            Parameter('kp', Parameter.Type.DOUBLE, 512.25)])
        assert result.successful, result.reason
        text = dump(context, ctl)
        before = {name: ctl.get_parameter(name).value for name in ctl._parameters}
    finally:
        ctl.destroy_node()
    path = str(tmp_path / 'controller.yaml')
    with open(path, 'w', encoding='utf-8') as stream:
        stream.write(text)
    after, (table, gains) = _in_new_context(path, lambda ctx: Controller(context=ctx),
                                            lambda node: (node.loop.table, node.loop.pid.gains))
    assert table.rows.dtype == np.float64 and np.array_equal(table.rows, rows)
    assert np.array_equal(table.pressures_pa, pressures) and gains.kp == 512.25
    assert set(after) == set(before)
    assert all(_same(before[n], after[n]) for n in before), \
        [n for n in before if not _same(before[n], after[n])]
    # An unlearned controller: rows [] in the dump (rcl reads it as no value): zeros.
    path = str(tmp_path / 'fresh.yaml')
    with open(path, 'w', encoding='utf-8') as stream:
        stream.write(fresh)
    assert 'rows: []' in fresh
    after, table = _in_new_context(path, lambda ctx: Controller(context=ctx),
                                   lambda node: node.loop.table)
    assert list(after['table.rows']) == [] and table.rows.shape == (7, 3200)
    assert not np.any(table.rows)


def test_dump_round_trips_the_learned_ilc_table(context, tmp_path):
    ilc = Ilc(context=context)
    try:
        rng = np.random.default_rng(77)
        for k, dp in enumerate((0.0, 100_000.0, 250_000.0, 100_000.0)):
            record = _record(dp)
            record.error = rng.normal(0.0, 2e-5, record.error.size)
            record.trial_id = k
            ilc.trial_callback(_messages.pack_trial(record))
        assert [o.action for o in ilc.outcomes] == ['updated'] * 4
        learned = ilc.learner.table.rows.copy()
        assert np.count_nonzero(np.any(learned, axis=1)) == 3
        text = dump(context, ilc)
    finally:
        ilc.destroy_node()
    path = str(tmp_path / 'ilc.yaml')
    with open(path, 'w', encoding='utf-8') as stream:
        stream.write(text)
    after, table = _in_new_context(path, lambda ctx: Ilc(context=ctx),
                                   lambda node: node._initial_table(learned.shape[1], 16_000.0))
    rows = np.asarray(after['table.rows'], dtype=np.float64).reshape(learned.shape)
    assert np.array_equal(rows, learned) and np.array_equal(table.rows, learned)

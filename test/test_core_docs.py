"""
Meta-tests of the core in the spirit of python-control's docstrings_test and kwargs_test.

Every public module-level function and class, and every public method and property of
those classes, in the ROS-free core has a docstring; every callable that takes
``**kwargs`` rejects an unknown keyword (STYLE "What to absorb" 8 and 9).
"""

import importlib
import inspect

import numpy as np
from poppet_valve_ros.controllers.lookup_table import LookupTable
from poppet_valve_ros.valve_model.params import ValveParams
import pytest

MODULES = [
    'poppet_valve_ros.valve_model.nominal', 'poppet_valve_ros.valve_model.params',
    'poppet_valve_ros.valve_model.pneumatics', 'poppet_valve_ros.valve_model.valve',
    'poppet_valve_ros.controllers.pid', 'poppet_valve_ros.controllers.dither',
    'poppet_valve_ros.controllers.lookup_table', 'poppet_valve_ros.controllers.ilc',
    'poppet_valve_ros.controllers.table_learning',
    'poppet_valve_ros.controllers.control_loop', 'poppet_valve_ros.analysis.loop',
    'poppet_valve_ros.references', 'poppet_valve_ros.metrics', 'poppet_valve_ros.errors',
    'poppet_valve_ros.experiment.offline', 'poppet_valve_ros.experiment.report',
    'poppet_valve_ros.experiment.paper', 'poppet_valve_ros.experiment.figures',
    'poppet_valve_ros.experiment.experiment',
]


def _public_objects():
    """Yield ``(qualified name, object)`` of every public function, class and method."""
    for name in MODULES:
        module = importlib.import_module(name)
        yield name, module
        for attr, obj in vars(module).items():
            if attr.startswith('_') or getattr(obj, '__module__', None) != name:
                continue
            if not (inspect.isfunction(obj) or inspect.isclass(obj)):
                continue
            yield f'{name}.{attr}', obj
            if inspect.isclass(obj):
                for meth, member in vars(obj).items():
                    if meth.startswith('_'):
                        continue
                    if isinstance(member, (staticmethod, classmethod)):
                        member = member.__func__
                    if isinstance(member, property):
                        member = member.fget
                    if inspect.isfunction(member):
                        yield f'{name}.{attr}.{meth}', member


def _var_keyword_callables():
    for qualname, obj in _public_objects():
        if inspect.ismodule(obj):
            continue
        # Classes: only a constructor they define (not object's, Exception's, Enum's).
        target = vars(obj).get('__init__') if inspect.isclass(obj) else obj
        if target is None:
            continue
        try:
            params = inspect.signature(target).parameters.values()
        except (TypeError, ValueError):
            continue
        if any(p.kind is p.VAR_KEYWORD for p in params):
            yield qualname


def test_every_public_object_has_a_docstring():
    objects = list(_public_objects())
    missing = [q for q, obj in objects if not (inspect.getdoc(obj) or '').strip()]
    print(f'{len(objects)} public modules, classes, functions and methods checked')
    assert not missing, 'missing docstrings: ' + ', '.join(missing)


#: Every ``**kwargs`` callable of the core, with a call carrying one unknown keyword.
KWARGS_PROBES = {
    'poppet_valve_ros.controllers.lookup_table.LookupTable.zeros':
        lambda: LookupTable.zeros((0.0,), n_samples=4, colour='red'),
    'poppet_valve_ros.controllers.lookup_table.LookupTable.from_dict':
        lambda: LookupTable.from_dict(LookupTable.zeros((0.0,), n_samples=4).to_dict(),
                                      colour='red'),
    'poppet_valve_ros.valve_model.params.ValveParams.replace':
        lambda: ValveParams().replace(colour={'red': 1}),
}


def test_kwargs_callables_all_have_a_probe():
    found = set(_var_keyword_callables())
    print('callables taking **kwargs:', sorted(found))
    # A new **kwargs callable needs a probe here (python-control kwargs_test.py rule).
    assert found == set(KWARGS_PROBES)


@pytest.mark.parametrize('name', sorted(KWARGS_PROBES))
def test_kwargs_callables_reject_unknown_keywords(name):
    with pytest.raises(Exception) as info:
        KWARGS_PROBES[name]()
    print(name, '->', type(info.value).__name__, info.value)
    assert isinstance(info.value, (TypeError, ValueError))
    assert 'colour' in str(info.value)


def test_lookup_table_kwargs_still_pass_known_keywords():
    table = LookupTable.zeros((0.0, 1e5), n_samples=4, current_limit=1.0,
                              extrapolation='error')
    assert table.extrapolation == 'error' and table.current_limit == 1.0
    np.testing.assert_array_equal(table.rows, 0.0)

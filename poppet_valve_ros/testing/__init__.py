"""
Development tools of the tests and benchmarks; no node, core or firmware module imports them.

- :mod:`~poppet_valve_ros.testing.rig`: the one test rig (waits, service and parameter
  calls, the in-process stack, the lockstep valve node, the offline reference, processes).
- :mod:`~poppet_valve_ros.testing.echo_host`: a minimal python-can host of the valve
  protocol, run in-process or as ``python -m poppet_valve_ros.testing.echo_host``.

The product (``nodes``, ``bridge``, ``controllers``, ``can_codec``, ``firmware``,
``valve_model``) never imports this package (``test/test_testing_isolation.py`` checks it).
No console script points here.
"""

"""
The controller's reference and feedforward changed at run time (real rclpy, one process).

``reference.*`` set between trials take effect at the next trial; ``feedforward`` picks the
table (eq. 6), the generalising feedforward (``general.*``) or none; a change that cannot
work (a learned table of another length in use, ``general`` without weights, a broken
multi-step) is refused with its reason and changes nothing.
"""

import numpy as np
from poppet_valve_ros.controllers.air_force import AirForce
from poppet_valve_ros.controllers.basis_feedforward import BasisFeedforward
from poppet_valve_ros.controllers.basis_feedforward import ReferenceBasis
from poppet_valve_ros.controllers.flow_characteristic import FlowCharacteristic
from poppet_valve_ros.controllers.flow_reference import flow_profile
from poppet_valve_ros.controllers.flow_reference import smoothed_pressure
from poppet_valve_ros.references import multi_step
import pytest

rclpy = pytest.importorskip('rclpy')

from geometry_msgs.msg import Vector3Stamped  # noqa: E402,I100 (needs rclpy)
from poppet_valve_ros.nodes import _messages  # noqa: E402
from poppet_valve_ros.nodes.controller import Controller  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import FluidPressure  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402

pytestmark = pytest.mark.ros

RATE = 2_000.0
SHORT = {'sample_rate_hz': RATE, 'table.sample_rate_hz': RATE, 'table.pressures_pa': [0.0],
         'reference.type': 'step', 'reference.duration': 0.05, 'reference.delay': 0.01,
         'hold_time': 0.01, 'pressure_window': 0.005, 'settle_time': 0.005,
         'dither_amplitude': 0.0, 'start_enabled': True}
MAX_SAMPLES = 10_000


class Rig:
    """The controller and a probe on ``controller/trial``, one executor."""

    def __init__(self, context, **changes):
        values = dict(SHORT, **changes)
        self.controller = Controller(context=context, parameter_overrides=[
            Parameter(k, value=v) for k, v in values.items()])
        self.probe = rclpy.create_node('probe', context=context)
        self.records = []
        self.probe.create_subscription(
            Float64MultiArray, 'controller/trial',
            lambda m: self.records.append(_messages.unpack_trial(m)), 10)
        self.executor = SingleThreadedExecutor(context=context)
        for node in (self.controller, self.probe):
            self.executor.add_node(node)
        self._k = 0

    def trial(self, before=None, fill=None):
        """
        Run one trial, the poppet lagging its reference by 10 %; return its record.

        ``before(k, stamp_ns)`` runs ahead of each state sample (k: the trial sample it
        will be, -1 outside the trial); ``fill(n, state)``, where given, fills the state
        message of the rig's n-th sample (``position`` and ``effort``) instead.
        """
        loop, n = self.controller.loop, len(self.records)
        start = loop.trial_id
        loop.request_trial()
        state = JointState(name=['poppet'], position=[0.0],
                           effort=[] if fill is None else [0.0])
        for _ in range(MAX_SAMPLES):
            if loop.trial_id > start and loop.trial_sample < 0:
                break
            stamp = 1_000_000_000 + 500_000 * self._k
            if before is not None:
                before(loop.trial_sample, stamp)
            if fill is None:
                state.position[0] = 0.9 * loop.last_reference_m
            else:
                fill(self._k, state)
            state.header.stamp.sec, state.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
            self.controller.state_callback(state)
            self._k += 1
        for _ in range(400):
            if len(self.records) > n:
                break
            self.executor.spin_once(timeout_sec=0.05)
        assert len(self.records) == n + 1, 'no trial record'
        return self.records[-1]

    def set(self, **values):
        """Set parameters on the controller, all or none; return the reason of a refusal."""
        result = self.controller.set_parameters_atomically(
            [Parameter(k, value=v) for k, v in values.items()])
        return [] if result.successful else [result.reason]

    def close(self):
        for node in (self.controller, self.probe):
            self.executor.remove_node(node)
            node.destroy_node()
        self.executor.shutdown()


def test_a_new_reference_takes_effect_at_the_next_trial(context):
    rig = Rig(context)
    try:
        first = rig.trial()
        assert first.reference[-1] == pytest.approx(rig.controller.reference.positions[-1])
        assert rig.set(**{'reference.end': 2.4e-4}) == []
        second = rig.trial()
        assert second.reference[-1] == pytest.approx(2.4e-4)
        assert second.reference_name != first.reference_name
        # A two-step profile, 0.08 s long: zero table rows follow its length.
        assert rig.set(**{'reference.type': 'multi',
                          'reference.levels': [4e-5, 2e-4, 3e-4],
                          'reference.times': [0.01, 0.04],
                          'reference.duration': 0.08}) == []
        third = rig.trial()
        expected = multi_step([4e-5, 2e-4, 3e-4], [0.01, 0.04], 4e-3, 0.08, RATE)
        np.testing.assert_allclose(third.reference, expected.positions)
        np.testing.assert_array_equal(third.feedforward, 0.0)
    finally:
        rig.close()


def test_changes_that_cannot_work_are_refused_and_change_nothing(context):
    rows = list(np.full(int(0.05 * RATE), 0.01))
    rig = Rig(context, **{'table.rows': rows})
    try:
        before = rig.controller.reference
        reasons = rig.set(**{'reference.duration': 0.08})   # the table: 100 samples
        assert reasons and 'samples' in reasons[0], reasons
        reasons = rig.set(**{'reference.type': 'multi', 'reference.levels': [4e-5],
                             'reference.times': [0.01]})
        assert reasons and 'len(levels) == len(times) + 1' in reasons[0], reasons
        reasons = rig.set(feedforward='general')
        assert reasons and 'needs general.pressures_pa' in reasons[0], reasons
        reasons = rig.set(**{'general.pressures_pa': [0.0], 'general.weights': [1.0, 2.0]})
        size = ReferenceBasis(RATE).size
        assert reasons and f'general.weights must hold {size} weights' in reasons[0], reasons
        assert rig.controller.reference is before
        record = rig.trial()
        np.testing.assert_allclose(record.feedforward, 0.01)       # the table still
    finally:
        rig.close()


def test_the_general_feedforward_serves_a_reference_of_another_length(context):
    rows = list(np.full(int(0.05 * RATE), 0.01))
    rig = Rig(context, **{'table.rows': rows})
    basis = ReferenceBasis(RATE)
    weights = np.zeros((2, basis.size))
    weights[:, 1] = [1.0, 3.0]                      # the velocity weight at 0 and 0.2 MPa
    try:
        assert rig.set(**{'general.pressures_pa': [0.0, 0.2e6],
                          'general.weights': list(weights.ravel()),
                          'feedforward': 'general'}) == []
        assert rig.set(**{'reference.duration': 0.08}) == []   # table not in use
        record = rig.trial()
        general = BasisFeedforward(basis, (0.0, 0.2e6), weights)
        assert len(record.feedforward) == int(0.08 * RATE)
        np.testing.assert_allclose(record.feedforward,
                                   general.row(record.reference, record.dp_init_pa))
        assert np.max(np.abs(record.feedforward)) > 0.0
        # Back to the table: refused, its rows are of another length; 'none' is not.
        reasons = rig.set(feedforward='table')
        assert reasons and 'samples' in reasons[0], reasons
        assert rig.set(feedforward='none') == []
        np.testing.assert_array_equal(rig.trial().feedforward, 0.0)
    finally:
        rig.close()


VALVE = FlowCharacteristic((0.0, 0.1e-3, 0.3e-3, 1.0e-3), (1e-12, 1e-9, 6e-9, 6.3e-9), 0.4)
FLOW = {'reference.type': 'flow_step', 'reference.flow_start': 1.0e-4,
        'reference.flow_end': 8.0e-4, 'reference.rise_time': 8.0e-3}


def _flow_trial(rig, pressure_of, flow_every=20):
    """
    Run a trial with the upstream pressure ``pressure_of(k)`` [Pa] at trial sample k.

    A flow reading ``1e-6 * k`` kg/s of every ``flow_every``-th sample arrives as the
    bridge sends it, before that sample's state (and so stamped below it). Returns the
    record and the samples that had a reading.
    """
    controller, flow, read = rig.controller, Vector3Stamped(), []

    def before(k, stamp):
        controller.pressure_callback(FluidPressure(fluid_pressure=pressure_of(max(k, 0))))
        if k >= 0 and k % flow_every == 0:
            flow.header.stamp.sec, flow.header.stamp.nanosec = divmod(stamp - 1000,
                                                                      1_000_000_000)
            flow.vector.x = 1e-6 * k
            controller.flow_callback(flow)
            read.append(k)
    return rig.trial(before), read


def test_a_mass_flow_profile_is_followed_and_anticipates_the_pressure(context):
    rig = Rig(context)
    try:
        reasons = rig.set(**FLOW)
        assert reasons and "needs the valve's flow characteristic" in reasons[0], reasons
        assert rig.set(**{'flow.knots_m': list(VALVE.knots_m),
                          'flow.conductances': list(VALVE.conductances),
                          'flow.critical_ratio': VALVE.critical_ratio}) == []
        rig.controller.pressure_callback(FluidPressure(fluid_pressure=3.0e5))
        assert rig.set(**dict(FLOW, feedforward='none')) == []
        profile = flow_profile({'type': 'flow_step', 'start': 1.0e-4, 'end': 8.0e-4,
                                'rise_time': 8.0e-3, 'delay': 0.01, 'duration': 0.05}, RATE)
        n = profile.size

        def sag(k):                 # the supply sags while the valve opens
            return 3.0e5 - 4.0e4 * np.exp(-((k - 30) / 10.0) ** 2)
        first, read = _flow_trial(rig, sag)
        np.testing.assert_allclose(VALVE.mass_flow(first.reference, 3.0e5), profile,
                                   rtol=1e-9)
        np.testing.assert_allclose(first.upstream_pressure, [sag(k) for k in range(n)])
        # Every reading at its sample, NaN elsewhere.
        assert read and np.all(np.isnan(np.delete(first.mass_flow, read)))
        np.testing.assert_allclose(first.mass_flow[read], 1e-6 * np.array(read))
        # The next trial of the same mode opens further where the last one's pressure sagged.
        second, _ = _flow_trial(rig, sag)
        predicted = smoothed_pressure(first.upstream_pressure, RATE)
        np.testing.assert_allclose(VALVE.mass_flow(second.reference, predicted), profile,
                                   rtol=1e-9)
        assert second.reference[30] > first.reference[30] * 1.02
        # The sensor's lag only says how the estimate meets the readings: the profile, its
        # trace and the reference made from it stay.
        made, kept = rig.controller.reference, rig.controller.flow_reference
        assert rig.controller._sensed is None
        assert rig.set(**{'flow.sensor_time_constant': 1.0e-3}) == []
        assert rig.controller.flow.sensor_time_constant_s == 1.0e-3
        assert rig.controller._sensed is not None
        assert rig.controller.flow_reference is kept and rig.controller.reference is made
        assert rig.controller.loop.reference is made
        third, _ = _flow_trial(rig, sag)
        np.testing.assert_allclose(
            VALVE.mass_flow(third.reference, smoothed_pressure(second.upstream_pressure, RATE)),
            profile, rtol=1e-9)
        # Another mode has no trace of its own yet: the pressure now.
        assert rig.set(feedforward='table') == []
        np.testing.assert_allclose(VALVE.mass_flow(rig.controller.reference.positions,
                                                   sag(n - 1)), profile, rtol=1e-9)
    finally:
        rig.close()


def test_a_requested_trial_makes_the_profile_at_the_pressure_now(context):
    """A profile set while the supply was off: its first trial opens for the pressure now."""
    from std_srvs.srv import Trigger
    rig = Rig(context)
    try:
        assert rig.set(**{'flow.knots_m': list(VALVE.knots_m),
                          'flow.conductances': list(VALVE.conductances),
                          'flow.critical_ratio': VALVE.critical_ratio}) == []
        assert rig.set(**dict(FLOW, feedforward='none')) == []     # at the ambient pressure
        assert np.all(rig.controller.reference.positions == 0.0)  # no flow without one
        rig.controller.pressure_callback(FluidPressure(fluid_pressure=3.0e5))
        answer = rig.controller.start_trial_callback(Trigger.Request(), Trigger.Response())
        assert answer.success, answer.message
        profile = flow_profile({'type': 'flow_step', 'start': 1.0e-4, 'end': 8.0e-4,
                                'rise_time': 8.0e-3, 'delay': 0.01, 'duration': 0.05}, RATE)
        made = rig.controller.reference.positions.copy()
        np.testing.assert_allclose(VALVE.mass_flow(made, 3.0e5), profile, rtol=1e-9)
        record = rig.trial()
        np.testing.assert_array_equal(record.reference, made)
        assert np.max(record.reference) > 1e-4
        # Once a trial of the mode left its trace, a request at that pressure keeps that
        # trace's reference (within 5 % of where the trace started) ...
        after = rig.controller.reference.positions.copy()
        rig.controller.pressure_callback(FluidPressure(fluid_pressure=3.1e5))
        assert rig.controller.start_trial_callback(Trigger.Request(),
                                                   Trigger.Response()).success
        np.testing.assert_array_equal(rig.controller.reference.positions, after)
        rig.trial()
        after = rig.controller.reference.positions.copy()
        # ... and a request at another pressure opens for that pressure: the trace of
        # 0.3 MPa says nothing there.
        rig.controller.pressure_callback(FluidPressure(fluid_pressure=2.0e5))
        assert rig.controller.start_trial_callback(Trigger.Request(),
                                                   Trigger.Response()).success
        np.testing.assert_allclose(VALVE.mass_flow(rig.controller.reference.positions, 2.0e5),
                                   profile, rtol=1e-9)
        assert not np.array_equal(rig.controller.reference.positions, after)
    finally:
        rig.close()


def test_the_controllers_trials_start_at_a_reading_of_the_flow_sensor(context):
    """Readings every 20 samples, in the hold too: a trial has one at its first sample."""
    rig = Rig(context)
    try:
        controller, flow, count = rig.controller, Vector3Stamped(), [0]

        def before(k, stamp):
            count[0] += 1
            if count[0] % 20 == 7:          # at some phase of the rig's own samples
                flow.header.stamp.sec, flow.header.stamp.nanosec = divmod(stamp - 1000,
                                                                          1_000_000_000)
                flow.vector.x = 1.0e-4
                controller.flow_callback(flow)
        rig.trial(before)       # its hold (20 samples here) is over before two intervals
        assert controller.loop.reading_period == 20
        for _ in range(3):
            record = rig.trial(before)
            read = np.flatnonzero(np.isfinite(record.mass_flow))
            np.testing.assert_array_equal(read, np.arange(0, len(record.mass_flow), 20))
    finally:
        rig.close()


def test_a_profile_set_again_anticipates_from_its_first_trial(context):
    """Each profile keeps its traces while the characteristic stays; a new one drops them."""
    rig = Rig(context)
    try:
        characteristic = {'flow.knots_m': list(VALVE.knots_m),
                          'flow.conductances': list(VALVE.conductances),
                          'flow.critical_ratio': VALVE.critical_ratio}
        assert rig.set(**characteristic) == []
        rig.controller.pressure_callback(FluidPressure(fluid_pressure=3.0e5))
        assert rig.set(**dict(FLOW, feedforward='none')) == []

        def sag(k):
            return 3.0e5 - 4.0e4 * np.exp(-((k - 30) / 10.0) ** 2)
        first, _ = _flow_trial(rig, sag)
        anticipated = rig.controller.reference.positions.copy()
        assert anticipated[30] > first.reference[30] * 1.02
        # Another profile, then this one again: its next trial anticipates at once.
        assert rig.set(**{'reference.flow_end': 6.0e-4}) == []
        assert rig.controller.reference.positions[30] < anticipated[30]
        assert rig.set(**{'reference.flow_end': FLOW['reference.flow_end']}) == []
        np.testing.assert_array_equal(rig.controller.reference.positions, anticipated)
        # The profiles followed longest ago go first, beyond the bound.
        from poppet_valve_ros.controllers.flow_reference import MAX_PROFILES_KEPT
        for j in range(MAX_PROFILES_KEPT + 2):
            assert rig.set(**{'reference.flow_end': 5.0e-4 + 1.0e-5 * j}) == []
        assert len(rig.controller._flow_references) == MAX_PROFILES_KEPT
        assert rig.set(**{'reference.flow_end': FLOW['reference.flow_end']}) == []
        assert rig.controller.flow_reference.trace('none', 3.0e5) is None
        # Another characteristic: the traces were of the old one; the profile starts anew.
        first, _ = _flow_trial(rig, sag)
        assert rig.controller.flow_reference.trace('none', 3.0e5) is not None
        assert rig.set(**{'flow.critical_ratio': 0.45}) == []
        assert rig.set(**{'reference.flow_end': 6.0e-4}) == []
        assert rig.set(**{'reference.flow_end': FLOW['reference.flow_end']}) == []
        assert rig.controller.flow_reference.trace('none', 3.0e5) is None
    finally:
        rig.close()


#: Coefficients of a made-up air force (test_core_air_force checks the model itself).
AIR = AirForce((0.0, 1.7e-6, 3.0, -1.1e5), VALVE)


def _set_air_force(rig, **values):
    """Set the flow characteristic and AIR on the controller with ``values``; the reasons."""
    return rig.set(**{'flow.knots_m': list(VALVE.knots_m),
                      'flow.conductances': list(VALVE.conductances),
                      'air_force.coefficients': list(AIR.coefficients), **values})


def test_stiffness_compensation_needs_the_air_force_and_acts_on_the_error(context):
    rig = Rig(context)
    try:
        loop = rig.controller.loop
        reasons = rig.set(stiffness_compensation=1.0)
        assert reasons and 'needs air_force.coefficients' in reasons[0], reasons
        reasons = rig.set(**{'air_force.coefficients': [0.0, 1.7e-6, 3.0, -110.0]})
        assert reasons and 'need the flow characteristic' in reasons[0], reasons
        assert loop.stiffness is None
        assert _set_air_force(rig, stiffness_compensation=1.5) == []
        gain = loop.stiffness(np.array([0.05e-3, 0.15e-3]), 4.0e5)
        assert np.all(gain > 0.0)
        rig.controller.pressure_callback(FluidPressure(fluid_pressure=4.0e5))
        record = rig.trial()
        # The trial took the gain along its reference at its dP_init: 1.5 x the air's.
        expected = 1.5 * AIR.stiffness_gain(record.reference, 101_325.0 + record.dp_init_pa)
        assert np.max(expected) > 100.0
        np.testing.assert_allclose(loop._ks, expected)
        assert rig.set(stiffness_compensation=0.0) == [] and loop.stiffness is None
        rig.trial()
        assert loop._ks is None
    finally:
        rig.close()


def test_pressure_feedforward_needs_the_air_force_and_feeds_a_trial_with_a_feedforward(context):
    rig = Rig(context)
    try:
        loop = rig.controller.loop
        reasons = rig.set(pressure_feedforward=1.0)
        assert reasons and 'needs air_force.coefficients' in reasons[0], reasons
        assert loop.pressure_feedforward is None
        assert _set_air_force(rig, pressure_feedforward=0.8) == []
        rig.controller.pressure_callback(FluidPressure(fluid_pressure=4.0e5))
        record = rig.trial()
        # The trial took the gain along its reference at its dP_init: 0.8 x di_s/dp_1.
        expected = 0.8 * AIR.pressure_gain(record.reference, 101_325.0 + record.dp_init_pa)
        assert np.min(np.abs(expected)) > 1.0e-6   # [A/Pa]
        np.testing.assert_allclose(loop._kp, expected)
        # Feedback alone has no feedforward, this one neither.
        assert rig.set(feedforward='none') == [] and loop.pressure_feedforward is None
        rig.trial()
        assert loop._kp is None
        assert rig.set(feedforward='table') == [] and loop.pressure_feedforward is not None
        assert rig.set(pressure_feedforward=0.0) == [] and loop.pressure_feedforward is None
    finally:
        rig.close()


def test_the_pressure_feedforward_fades_in_over_dp_init_and_a_broken_fade_is_refused(context):
    rig = Rig(context)
    try:
        loop = rig.controller.loop
        assert _set_air_force(rig, pressure_feedforward=0.8) == []
        rig.controller.pressure_callback(FluidPressure(fluid_pressure=4.0e5))
        # A fade whose middle is the trial's dP_init: half the gain.
        dp = rig.trial().dp_init_pa
        assert 2.5e5 < dp < 3.3e5
        assert rig.set(pressure_feedforward_fade=[dp - 1.0e5, dp + 1.0e5]) == []
        record = rig.trial()
        weight = (record.dp_init_pa - (dp - 1.0e5)) / 2.0e5
        assert 0.4 < weight < 0.6
        expected = weight * 0.8 * AIR.pressure_gain(record.reference,
                                                    101_325.0 + record.dp_init_pa)
        np.testing.assert_allclose(loop._kp, expected, rtol=1e-9)
        # Whole above the fade, off below it (zeros: the term adds nothing).
        assert rig.set(pressure_feedforward_fade=[0.0, 1.0e5]) == []
        record = rig.trial()
        np.testing.assert_allclose(loop._kp, 0.8 * AIR.pressure_gain(
            record.reference, 101_325.0 + record.dp_init_pa), rtol=1e-9)
        assert rig.set(pressure_feedforward_fade=[5.0e5, 6.0e5]) == []
        rig.trial()
        assert not np.any(loop._kp)
        # A broken fade is refused with its reason; the one in use stays.
        for bad, why in (([2.0e5, 1.0e5], 'fade must be'), ([1.0e5], 'fade must be'),
                         ([float('nan'), 1.0e5], 'non-finite')):
            reasons = rig.set(pressure_feedforward_fade=bad)
            assert reasons and why in reasons[0], reasons
        assert list(rig.controller.get_parameter('pressure_feedforward_fade').value) == [
            5.0e5, 6.0e5]
        rig.trial()
        assert not np.any(loop._kp)
    finally:
        rig.close()


def test_rows_of_the_references_own_are_added_in_its_general_trials(context):
    """
    ``profile_rows.*`` under the reference's name: added to feedforward ``general``.

    The record keeps the sum in its feedforward and the rows' part in ``profile_part``
    (what the ilc node learns them from); rows under another name, or feedforward
    ``none``, add nothing; broken rows, or rows of another length than the reference in
    use, are refused with their reason and change nothing.
    """
    rig = Rig(context)
    basis = ReferenceBasis(RATE)
    weights = np.zeros((1, basis.size))
    weights[0, 1] = 2.0
    n = int(0.05 * RATE)
    own = np.vstack([np.full(n, 0.01), np.linspace(0.0, 0.04, n)])
    name = rig.controller.reference.name
    rows = {'profile_rows.references': [name], 'profile_rows.pressures_pa': [0.0, 2.0e5],
            'profile_rows.samples': [n], 'profile_rows.rows': list(own.ravel())}
    try:
        from poppet_valve_ros.nodes.controller import reference_name
        assert name == reference_name({'type': 'step', 'start': 4e-5, 'end': 3.2e-4,
                                       'rise_time': 4e-3, 'delay': 0.01, 'duration': 0.05})
        assert rig.set(**{'general.pressures_pa': [0.0], 'general.weights':
                          list(weights.ravel()), 'feedforward': 'general', **rows}) == []
        rig.controller.pressure_callback(FluidPressure(fluid_pressure=101_325.0 + 1.0e5))
        record = rig.trial()
        assert record.reference_name == name
        part = own[0] + (own[1] - own[0]) * record.dp_init_pa / 2.0e5      # eq. (6)
        assert record.dp_init_pa == pytest.approx(1.0e5)
        np.testing.assert_allclose(record.profile_part, part)
        general = BasisFeedforward(basis, (0.0,), weights)
        np.testing.assert_allclose(record.feedforward,
                                   general.row(record.reference, record.dp_init_pa) + part)
        # Broken rows are refused, and the rows in use stay.
        for bad, reason in [
                ({'profile_rows.rows': list(own.ravel())[:-1]}, 'holds 199 values'),
                ({'profile_rows.references': [name, name], 'profile_rows.samples': [n, n]},
                 'name each reference once'),
                ({'profile_rows.rows': [float('nan')] + list(own.ravel())[1:]}, 'finite'),
                ({'profile_rows.rows': list(own.ravel() * 100.0)}, 'limit'),
                ({'profile_rows.samples': [n + 1], 'profile_rows.rows':
                  list(np.zeros(2 * (n + 1)))}, f'have {n + 1} samples, the reference {n}')]:
            reasons = rig.set(**bad)
            assert reasons and reason in reasons[0], (bad.keys(), reasons)
        np.testing.assert_allclose(rig.trial().profile_part, part)
        # Rows of another reference only: none added, and the record says so.
        assert rig.set(**{'profile_rows.references': ['ramp(end=0.0003)']}) == []
        record = rig.trial()
        assert record.profile_part is None
        np.testing.assert_allclose(record.feedforward,
                                   general.row(record.reference, record.dp_init_pa))
        # Its own again, but feedback alone: nothing added.
        assert rig.set(**{'profile_rows.references': [name], 'feedforward': 'none'}) == []
        record = rig.trial()
        assert record.profile_part is None
        np.testing.assert_array_equal(record.feedforward, 0.0)
    finally:
        rig.close()


def test_friction_tracking_adds_the_change_probed_in_the_hold_to_general_flow_trials(context):
    """
    ``friction_tracking``: the hold's dither probes the friction from valve/state's effort.

    The poppet moves with the dither by 2 um and the measured current has a part in phase
    with its velocity, 10 mA in the first trials (the baseline) and 12 mA after: the probe
    reads pi/4 of the 2 mA, and a flow profile's trial with feedforward ``general`` adds it,
    filtered, along its reference (the friction function of the basis), its record keeps
    the feedforward without it;
    with the parameter off, or feedback alone, nothing is added (the probe still runs).
    """
    from poppet_valve_ros.controllers.friction_tracking import FrictionTracker
    rig = Rig(context, dither_amplitude=0.04)
    controller = rig.controller
    basis = ReferenceBasis(RATE)
    w = 2 * np.pi * 400.0 / RATE

    def trial(quadrature_a):
        loop = controller.loop

        def fill(k, state):
            state.position[0] = 0.9 * loop.last_reference_m + 2e-6 * np.sin(w * k)
            held = w * (k - 0.5)        # the tick's current, half a sample before
            state.effort[0] = 0.1 + 0.03 * np.sin(held) + quadrature_a * np.cos(held)
        return rig.trial(lambda k, stamp: controller.pressure_callback(
            FluidPressure(fluid_pressure=3.0e5)), fill)
    try:
        assert rig.set(**{'flow.knots_m': list(VALVE.knots_m),
                          'flow.conductances': list(VALVE.conductances),
                          'flow.critical_ratio': VALVE.critical_ratio,
                          'general.pressures_pa': [0.0],
                          'general.weights': [0.0] * basis.size}) == []
        controller.pressure_callback(FluidPressure(fluid_pressure=3.0e5))
        assert rig.set(**dict(FLOW, feedforward='general', friction_tracking=True)) == []
        loop = controller.loop
        assert isinstance(loop.friction, FrictionTracker) and loop.friction_feedforward
        trial(0.010)                                # the first probe: no change yet
        assert loop.friction.last_change_a == 0.0
        record = trial(0.012)
        assert loop.friction.last_probe_a == pytest.approx(0.25 * np.pi * 0.002, rel=0.02)
        change = loop.friction.last_change_a        # filtered: 20 samples tell little
        assert 0.0 < change < loop.friction.last_probe_a
        np.testing.assert_allclose(loop._kc, change * basis.friction_shape(record.reference))
        assert np.max(np.abs(loop._kc)) > 0.9 * change
        np.testing.assert_array_equal(record.feedforward, 0.0)
        # Off, or feedback alone: the probe runs, nothing is added.
        for values in ({'friction_tracking': False}, {'friction_tracking': True,
                                                      'feedforward': 'none'}):
            assert rig.set(**values) == []
            assert not loop.friction_feedforward
            probes = loop.friction.probes
            trial(0.012)
            assert loop._kc is None and loop.friction.probes == probes + 1
        # Position references never take it.
        assert rig.set(**{'reference.type': 'step', 'feedforward': 'general'}) == []
        assert not loop.friction_feedforward
    finally:
        rig.close()

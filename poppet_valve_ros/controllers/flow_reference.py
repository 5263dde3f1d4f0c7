"""
A mass-flow profile [kg/s] followed as a poppet position reference, a trial ahead.

A flow profile becomes a position reference through the inverse of the valve's identified
flow characteristic (:class:`~poppet_valve_ros.controllers.flow_characteristic.
FlowCharacteristic`) at the upstream pressure the trial will see. The upstream pressure
drops and rings when the valve opens fast (Fig. 3 (b) of the paper): :class:`FlowReference`
predicts it from the pressure the last valid trial of the same feedforward mode measured,
sample by sample, so the reference opens further exactly where the pressure will sag
(anticipated a trial ahead, like the ILC itself); with no such trial yet, from the pressure
measured now. A trace is kept per pressure, so a profile that comes back to a pressure
after others anticipates from its first trial there (the controller keeps each profile's
traces while its characteristic stays). The trace is smoothed first
(:func:`smoothed_pressure`): what the pressure sensor's noise and the supply line's ringing
put into it would make the reference chatter at frequencies the poppet does not follow (at
0.05 MPa, where the opening's flow gain is small, the default offline run's flow step had
11.5 um of position error and 8.8 % overshoot with the raw trace, 6.4 um and 2.7 %
smoothed); the ringing's force on the poppet is the pressure feedforward's part
(:meth:`~poppet_valve_ros.controllers.air_force.AirForce.pressure_gain`). The controller
node and the offline bench both use it.
"""

import math

import numpy as np
from scipy.signal import butter
from scipy.signal import filtfilt

from poppet_valve_ros.errors import ValveConfigError
from poppet_valve_ros.references import ramp
from poppet_valve_ros.references import Reference
from poppet_valve_ros.references import smooth_step

#: Entry types of a mass-flow profile, and the position reference builders they borrow.
FLOW_TYPES = frozenset(('flow_step', 'flow_ramp'))
#: A mass-flow profile runs within [0, this) [kg/s].
MAX_FLOW_KG_S = 0.1
#: Cutoff of the zero-phase low pass on a predicting pressure trace [Hz] (2nd-order
#: Butterworth, forward and back): the sag of an opening passes, sensor noise does not.
PREDICTION_CUTOFF_HZ = 50.0
#: A trace predicts a trial whose upstream pressure now is within this share of the
#: pressure the trace started at (absolute; the nearest such trace), else no trace does.
#: 5 %: the pressure still sagged at a trial's end, when the next reference is made (2 %
#: at 0.05 MPa gauge on the emulated rig), is within it; pressures 0.05 MPa apart (11 %
#: of the absolute pressure at 0.125 MPa, 12 % at 0.30 MPa) are not.
TRACE_TOLERANCE = 0.05
#: Traces kept per feedforward mode (one per pressure visited, the oldest dropped).
MAX_TRACES = 16
#: Mass-flow profiles whose FlowReferences (and pressure traces) are kept, the most recent.
MAX_PROFILES_KEPT = 8


def zero_phase_low_pass(trace, sample_rate_hz, cutoff_hz):
    """
    Return a measured trace low-passed without delay (zero phase), in its own unit.

    ``filtfilt`` of a 2nd-order Butterworth at ``cutoff_hz`` [Hz]: 4th-order magnitude, no
    phase lag, so a sag or a peak stays where it was measured. The ends are padded with the
    trace mirrored over three periods of the cutoff (not with a reflection about the first
    and last sample, whose noise would then set the ends). A trace too short to filter
    comes back as it was.
    """
    trace = np.asarray(trace, dtype=float)
    b, a = butter(2, cutoff_hz / (0.5 * float(sample_rate_hz)))
    if trace.size <= 3 * max(len(a), len(b)):
        return trace.copy()
    pad = min(trace.size - 1, int(round(3.0 * sample_rate_hz / cutoff_hz)))
    return filtfilt(b, a, trace, padtype='even', padlen=pad)


def period_mean(trace, sample_rate_hz, frequency_hz):
    """
    Return a trace averaged over one period of ``frequency_hz`` [Hz], centred, in its unit.

    A moving average over ``round(sample_rate_hz / frequency_hz)`` samples: no delay, and no
    gain at that frequency and its harmonics, so a zero-mean ripple of that period (the
    dither's) is gone and the response under it is left. The ends, where the window would
    leave the trace, are held at the nearest full average; a trace too short comes back as
    it was.
    """
    trace = np.asarray(trace, dtype=float)
    n = max(1, int(round(float(sample_rate_hz) / float(frequency_hz))))
    if trace.size <= 2 * n + 1:
        return trace.copy()
    out = np.convolve(trace, np.ones(n) / n, mode='same')
    out[:n] = out[n]
    out[-n:] = out[-n - 1]
    return out


def smoothed_pressure(trace_pa, sample_rate_hz):
    """Return a pressure trace [Pa] smoothed to predict with (at PREDICTION_CUTOFF_HZ)."""
    return zero_phase_low_pass(trace_pa, sample_rate_hz, PREDICTION_CUTOFF_HZ)


def is_flow(spec):
    """Return True when a reference entry is a mass-flow profile (``type: flow_*``)."""
    return isinstance(spec, dict) and spec.get('type') in FLOW_TYPES


def flow_profile(spec, sample_rate_hz):
    """
    Return the mass flow per sample [kg/s] of a profile entry (``flow_step``, ``flow_ramp``).

    The keys are those of :func:`~poppet_valve_ros.references.smooth_step` and
    :func:`~poppet_valve_ros.references.ramp`, ``start`` and ``end`` in kg/s.

    Raises
    ------
    ValveConfigError
        Another type, flows outside [0, 0.1) kg/s, unknown or missing keys.

    """
    spec = dict(spec)
    spec.pop('name', None)
    kind = spec.pop('type', None)
    builders = {'flow_step': smooth_step, 'flow_ramp': ramp}
    if kind not in FLOW_TYPES:
        raise ValveConfigError(f'unknown mass-flow profile type {kind!r}; known: '
                               f'{sorted(builders)}')
    try:
        ends = [float(spec.get(k, 0.0)) for k in ('start', 'end')]
    except (TypeError, ValueError) as exc:
        raise ValveConfigError(f'mass-flow start and end must be numbers: {exc}') from exc
    if not all(math.isfinite(q) and 0.0 <= q < MAX_FLOW_KG_S for q in ends):
        raise ValveConfigError(f'a mass-flow profile runs within [0, {MAX_FLOW_KG_S}) kg/s, '
                               f'got {spec.get("start")!r} to {spec.get("end")!r}')
    try:
        return builders[kind](sample_rate_hz=sample_rate_hz, **spec).positions
    except TypeError as exc:
        raise ValveConfigError(f'unknown or missing keys for {kind!r}: {exc}') from exc


def position_reference(name, flow_kg_s, upstream_pressure_pa, characteristic,
                       sample_rate_hz):
    """
    Return the position reference of a flow profile at a predicted upstream pressure.

    ``upstream_pressure_pa`` is a value or a trace per sample [Pa] (absolute).
    """
    positions = characteristic.opening(flow_kg_s, upstream_pressure_pa)
    return Reference(name, np.asarray(positions, dtype=float), sample_rate_hz)


class FlowReference:
    """
    A flow profile and the position reference of its next trial, per feedforward mode.

    Parameters
    ----------
    name : str
        Name of the profile (and of the position references made from it).
    profile_kg_s : numpy.ndarray
        Mass flow per sample [kg/s].
    characteristic : FlowCharacteristic
        The valve's identified flow characteristic.
    sample_rate_hz : float
        Rate of the profile [Hz].

    """

    def __init__(self, name, profile_kg_s, characteristic, sample_rate_hz):
        self.name = name
        self.profile = np.asarray(profile_kg_s, dtype=float)
        self.characteristic = characteristic
        self.sample_rate_hz = float(sample_rate_hz)
        self._traces = {}
        #: The trace the last :meth:`reference` was made from, None: the pressure then.
        self.last_trace = None

    @classmethod
    def from_spec(cls, spec, characteristic, sample_rate_hz):
        """Build it from a profile entry (:func:`flow_profile`; ``name`` optional)."""
        return cls(spec.get('name') or spec['type'], flow_profile(spec, sample_rate_hz),
                   characteristic, sample_rate_hz)

    def __len__(self):
        return self.profile.size

    def trace(self, mode, upstream_pressure_pa):
        """Return the trace of ``mode`` that predicts at ``upstream_pressure_pa``, or None."""
        p = float(upstream_pressure_pa)
        near = [(abs(start - p), trace) for start, trace in self._traces.get(mode, ())
                if abs(start - p) <= TRACE_TOLERANCE * p]
        return min(near, key=lambda item: item[0])[1] if near else None

    def predicted_pressure(self, mode, upstream_pressure_pa):
        """
        Return the upstream pressure the next trial of ``mode`` is predicted to see [Pa].

        The trace of the last valid trial of that mode at this pressure (one that started
        within :data:`TRACE_TOLERANCE` of ``upstream_pressure_pa``, the pressure now,
        absolute; the nearest where several do), else the pressure now for every sample.
        """
        trace = self.trace(mode, upstream_pressure_pa)
        if trace is not None:
            return trace
        return np.full(self.profile.size, float(upstream_pressure_pa))

    def reference(self, mode, upstream_pressure_pa):
        """
        Return the position reference of the next trial of ``mode`` (Reference).

        :attr:`last_trace` is then the trace it was made from (None: the pressure now).
        """
        self.last_trace = self.trace(mode, upstream_pressure_pa)
        return position_reference(self.name, self.profile,
                                  self.predicted_pressure(mode, upstream_pressure_pa),
                                  self.characteristic, self.sample_rate_hz)

    def predicts_as_made(self, mode, upstream_pressure_pa):
        """
        Tell whether the last reference made still holds at this pressure [Pa].

        True where the trace that predicts now is the one it was made from; False where
        it was made from the pressure of then, or another trace predicts now.
        """
        trace = self.trace(mode, upstream_pressure_pa)
        return trace is not None and trace is self.last_trace

    def observe(self, mode, record):
        """
        Take a finished trial of ``mode``: its smoothed pressure predicts the next one's.

        The trace is smoothed by :func:`smoothed_pressure` and replaces the one of that
        mode at the same pressure (its first sample within :data:`TRACE_TOLERANCE`); at
        most :data:`MAX_TRACES` pressures are kept per mode, the oldest dropped.

        A trial with faults, or cut short, predicts nothing (returns False).
        """
        trace = np.asarray(record.upstream_pressure, dtype=float)
        if not record.is_valid or trace.size != self.profile.size \
                or not np.all(np.isfinite(trace)):
            return False
        smooth = smoothed_pressure(trace, self.sample_rate_hz)
        start = float(smooth[0])
        kept = [(p, t) for p, t in self._traces.get(mode, ())
                if abs(p - start) > TRACE_TOLERANCE * start]
        self._traces[mode] = (kept + [(start, smooth)])[-MAX_TRACES:]
        return True

    def forget(self):
        """Drop every trace (the rig changed: its supply line, say)."""
        self._traces.clear()


class KeptFlowReferences:
    """
    The FlowReferences of the profiles followed last, their pressure traces with them.

    A profile set again, after others, is served by its kept FlowReference, so it
    anticipates from its first trial; that holds while the characteristic it was made with
    stays (``key``: whatever names it, the same for the same characteristic). Keeping one of
    another key drops the others; at most ``limit`` are kept, the one followed longest ago
    dropped first. The controller node and the offline bench both keep theirs here.

    Parameters
    ----------
    limit : int
        Profiles kept, >= 1.

    """

    def __init__(self, limit=MAX_PROFILES_KEPT):
        if int(limit) < 1:
            raise ValveConfigError(f'limit must be >= 1, got {limit!r}')
        self.limit = int(limit)
        self._kept = {}                 # name -> (key, FlowReference), the newest last

    def __len__(self):
        return len(self._kept)

    def find(self, flow, key):
        """Return the kept FlowReference of ``flow``'s profile under ``key``, else ``flow``."""
        kept = self._kept.get(flow.name)
        if kept is not None and kept[0] == key and np.array_equal(kept[1].profile,
                                                                  flow.profile):
            return kept[1]
        return flow

    def keep(self, flow, key):
        """Keep ``flow`` (the profile followed now) under ``key``."""
        kept = {name: item for name, item in self._kept.items()
                if item[0] == key and name != flow.name}
        kept[flow.name] = (key, flow)
        self._kept = dict(list(kept.items())[-self.limit:])

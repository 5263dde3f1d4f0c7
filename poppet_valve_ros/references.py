"""
Poppet position references: the paper's trial and parametric shapes.

A reference is a :class:`Reference`: the sampled position [m] of one trial at a given
rate, plus the positions it starts from and ends at (the controller holds the start
before a trial and returns to it after).
"""

from dataclasses import dataclass
import math

import numpy as np

from poppet_valve_ros.errors import ValveConfigError


@dataclass(frozen=True)
class Reference:
    """
    One trial's reference.

    Attributes
    ----------
    name : str
        Identifier, e.g. ``'paper'``; stored in trial records.
    positions : numpy.ndarray
        Position per sample [m].
    sample_rate_hz : float
        Rate of ``positions`` [Hz].

    """

    name: str
    positions: np.ndarray
    sample_rate_hz: float

    @property
    def start(self):
        """First position [m] (held before the trial)."""
        return float(self.positions[0])

    @property
    def duration(self):
        """Trial length [s]."""
        return len(self.positions) / self.sample_rate_hz

    def __len__(self):
        return len(self.positions)


def _check(name, value, low=0.0, high=math.inf, low_open=False):
    ok = math.isfinite(value) and (value > low if low_open else value >= low) and value <= high
    if not ok:
        raise ValveConfigError(f'{name} must be within {"(" if low_open else "["}{low}, {high}],'
                               f' got {value!r}')


def _minimum_jerk(s):
    """Quintic 0 -> 1 with zero velocity and acceleration at both ends, ``s`` in [0, 1]."""
    s = np.clip(s, 0.0, 1.0)
    return s ** 3 * (10.0 - 15.0 * s + 6.0 * s ** 2)


def multi_step(levels, times, rise_time, duration, sample_rate_hz=16_000.0, name='multi'):
    """
    Smooth (minimum-jerk) steps between levels.

    Parameters
    ----------
    levels : sequence of float
        Positions [m]; ``levels[0]`` is the start, ``levels[i]`` is reached after the
        step that begins at ``times[i - 1]``.
    times : sequence of float
        Start times of the steps [s], increasing, ``len(levels) - 1`` of them.
    rise_time : float
        Duration of each step [s], > 0.
    duration : float
        Trial length [s].
    sample_rate_hz : float
        Rate [Hz].

    name : str
        Name of the reference.

    """
    _check('sample_rate_hz', sample_rate_hz, low_open=True)
    _check('rise_time', rise_time, low_open=True)
    _check('duration', duration, low_open=True)
    if len(levels) != len(times) + 1:
        raise ValveConfigError(f'need len(levels) == len(times) + 1, got {len(levels)} levels '
                               f'and {len(times)} times')
    if any(not math.isfinite(x) for x in levels):
        raise ValveConfigError(f'levels must be finite, got {list(levels)!r}')
    if list(times) != sorted(times) or any(t < 0 or t > duration for t in times):
        raise ValveConfigError(f'times must be increasing within [0, {duration}] s, '
                               f'got {list(times)!r}')
    n = int(round(duration * sample_rate_hz))
    t = np.arange(n) / sample_rate_hz
    y = np.full(n, float(levels[0]))
    for k, t0 in enumerate(times):
        y += (levels[k + 1] - levels[k]) * _minimum_jerk((t - t0) / rise_time)
    return Reference(name, y, float(sample_rate_hz))


def smooth_step(start, end, rise_time, delay=0.02, duration=0.2, sample_rate_hz=16_000.0):
    """One minimum-jerk step from ``start`` to ``end`` [m] beginning at ``delay`` [s]."""
    return multi_step([start, end], [delay], rise_time, duration, sample_rate_hz,
                      name=f'step_{start * 1e3:.3f}_{end * 1e3:.3f}mm_{rise_time * 1e3:.1f}ms')


def ramp(start, end, ramp_time, delay=0.02, duration=0.2, sample_rate_hz=16_000.0):
    """Linear ramp from ``start`` to ``end`` [m] over ``ramp_time`` [s] after ``delay``."""
    _check('ramp_time', ramp_time, low_open=True)
    _check('sample_rate_hz', sample_rate_hz, low_open=True)
    n = int(round(duration * sample_rate_hz))
    t = np.arange(n) / sample_rate_hz
    y = start + (end - start) * np.clip((t - delay) / ramp_time, 0.0, 1.0)
    return Reference(f'ramp_{start * 1e3:.3f}_{end * 1e3:.3f}mm', y, float(sample_rate_hz))


#: The reference used to reproduce the paper (assumption: the paper gives no numbers).
#: A fast opening from 0.04 mm to 0.32 mm in 4 ms, 20 ms into a 0.2 s trial
#: (3,200 samples at 16 kHz); fast against the 42 Hz loop, so feedback alone lags and
#: the flow rises quickly enough to make the supply ring.
PAPER_REFERENCE = dict(start=0.04e-3, end=0.32e-3, rise_time=4.0e-3, delay=0.02, duration=0.2)


def paper_reference(sample_rate_hz=16_000.0):
    """Build the paper-reproduction reference at ``sample_rate_hz`` [Hz]."""
    ref = smooth_step(sample_rate_hz=sample_rate_hz, **PAPER_REFERENCE)
    return Reference('paper', ref.positions, ref.sample_rate_hz)


def spec_name(spec):
    """
    Return a name that tells a reference mapping apart from any other: its type and keys.

    ``{'type': 'ramp', 'start': 4e-05, 'end': 0.00032, 'ramp_time': 0.01}`` is
    ``'ramp(end=0.00032, ramp_time=0.01, start=4e-05)'`` (keys sorted, values to 6
    significant digits, SI units; ``name`` left out); ``{'type': 'paper'}`` is ``'paper'``.
    Two mappings with one name make the same reference (at one rate), so what is learned
    for one reference (its own rows) can be kept under it.
    """
    spec = {k: v for k, v in dict(spec).items() if k != 'name'}
    kind = spec.pop('type', 'paper')

    def text(value):
        if isinstance(value, (list, tuple)):
            return '[' + ' '.join(text(v) for v in value) + ']'
        return f'{float(value):.6g}'
    if not spec:
        return str(kind)
    return f'{kind}(' + ', '.join(f'{k}={text(spec[k])}' for k in sorted(spec)) + ')'


def from_spec(spec, sample_rate_hz=16_000.0):
    """
    Build a reference from a mapping such as a ROS parameter or YAML entry.

    ``{'type': 'paper'}``, ``{'type': 'step', 'start': m, 'end': m, 'rise_time': s,
    'delay': s, 'duration': s}``, ``{'type': 'ramp', ...ramp_time...}`` or
    ``{'type': 'multi', 'levels': [...], 'times': [...], 'rise_time': s, 'duration': s}``.
    Unknown types or keys raise :class:`ValveConfigError`.
    """
    spec = dict(spec)
    kind = spec.pop('type', 'paper')
    builders = {'paper': paper_reference, 'step': smooth_step, 'ramp': ramp,
                'multi': multi_step}
    if kind not in builders:
        raise ValveConfigError(f'unknown reference type {kind!r}; known: {sorted(builders)}')
    try:
        return builders[kind](sample_rate_hz=sample_rate_hz, **spec)
    except TypeError as exc:
        raise ValveConfigError(f'unknown or missing keys for reference {kind!r}: {exc}'
                               ) from exc

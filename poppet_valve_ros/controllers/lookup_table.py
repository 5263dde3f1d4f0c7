r"""
Lookup table of feedforward rows over initial pressure differences (paper Sec. V-A/C).

Each row is the feedforward current ``f`` [A] of one trial, sample by sample, learned
at one initial pressure difference ``dP_init`` [Pa]. For a pressure between two rows
the feedforward is interpolated linearly, eq. (6) generalised:

.. math::

    f(P) = \frac{P_2 - P}{P_2 - P_1} f(P_1) + \frac{P - P_1}{P_2 - P_1} f(P_2),
    \qquad P_1 \le P \le P_2

(at the midpoint this is the mean of eq. (6)). Outside the table the policy is
``'clamp'`` (use the end row: the nearest learned disturbance; default) or ``'error'``
(raise). Tables are immutable; methods return new tables.
"""

import math

import numpy as np

from poppet_valve_ros.errors import ValveConfigError

#: The paper's table pressures (Sec. V-B) [Pa].
PAPER_PRESSURES_PA = (0.0, 50_000.0, 100_000.0, 150_000.0, 200_000.0, 250_000.0, 300_000.0)

EXTRAPOLATION_POLICIES = ('clamp', 'error')


class LookupTable:
    """
    Feedforward rows over sorted pressures.

    Parameters
    ----------
    pressures_pa : sequence of float
        Initial pressure differences [Pa], strictly increasing, finite, >= 0.
    rows : array_like, shape (n_pressures, n_samples)
        Feedforward current per pressure and sample [A], finite.
    sample_rate_hz : float
        Rate of the rows [Hz], > 0.
    current_limit : float, optional
        If given, every value must be within ``[-current_limit, current_limit]`` [A].
    extrapolation : {'clamp', 'error'}
        Policy outside ``[pressures_pa[0], pressures_pa[-1]]``.

    Raises
    ------
    ValveConfigError
        Unsorted or duplicate pressures, rows of the wrong length, NaN or infinite
        values, values beyond the current limit, bad rate or policy.

    Examples
    --------
    >>> t = LookupTable([250e3, 300e3], [[0.0, 0.2], [0.2, 0.4]], 16_000.0)
    >>> t.interpolate(275e3).tolist()
    [0.1, 0.30000000000000004]

    """

    def __init__(self, pressures_pa, rows, sample_rate_hz, current_limit=None,
                 extrapolation='clamp'):
        p = np.array(pressures_pa, dtype=float).reshape(-1)
        try:
            r = np.array(rows, dtype=float)
        except ValueError as exc:
            raise ValveConfigError(f'table rows must all have the same length: {exc}') from exc
        if p.size == 0:
            raise ValveConfigError('a lookup table needs at least one pressure')
        if r.ndim != 2 or r.shape[0] != p.size:
            raise ValveConfigError(f'rows must have shape ({p.size}, n_samples), got {r.shape}')
        if r.shape[1] == 0:
            raise ValveConfigError('rows must have at least one sample')
        if not np.all(np.isfinite(p)) or np.any(p < 0.0):
            raise ValveConfigError(f'pressures must be finite and >= 0 Pa, got {p.tolist()}')
        if np.any(np.diff(p) <= 0.0):
            raise ValveConfigError(f'pressures must be strictly increasing (sorted, no '
                                   f'duplicates), got {p.tolist()}')
        bad = ~np.isfinite(r)
        if bad.any():
            i, k = np.argwhere(bad)[0]
            raise ValveConfigError(f'row {i} (at {p[i]:.0f} Pa) has a non-finite value '
                                   f'{r[i, k]!r} at sample {k}')
        if current_limit is not None:
            worst = float(np.max(np.abs(r)))
            if worst > current_limit:
                raise ValveConfigError(f'feedforward {worst:.4g} A exceeds the current limit '
                                       f'{current_limit} A')
        if not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0.0):
            raise ValveConfigError(f'sample_rate_hz must be > 0 Hz, got {sample_rate_hz!r}')
        if extrapolation not in EXTRAPOLATION_POLICIES:
            raise ValveConfigError(f'extrapolation must be one of {EXTRAPOLATION_POLICIES}, '
                                   f'got {extrapolation!r}')
        p.flags.writeable = False
        r.flags.writeable = False
        #: Pressures [Pa], read-only.
        self.pressures_pa = p
        #: Rows [A], read-only, shape (n_pressures, n_samples).
        self.rows = r
        self.sample_rate_hz = float(sample_rate_hz)
        self.current_limit = current_limit
        self.extrapolation = extrapolation

    @classmethod
    def zeros(cls, pressures_pa=PAPER_PRESSURES_PA, n_samples=3200, sample_rate_hz=16_000.0,
              **kwargs):
        """Build an all-zero table, the starting point of learning."""
        return cls(pressures_pa, np.zeros((len(pressures_pa), n_samples)), sample_rate_hz,
                   **kwargs)

    @property
    def n_samples(self):
        """Return the number of samples per row."""
        return self.rows.shape[1]

    def index_of(self, pressure_pa, tolerance_pa=0.0):
        """Index of the row at ``pressure_pa`` within ``tolerance_pa`` [Pa], or ``None``."""
        k = int(np.argmin(np.abs(self.pressures_pa - pressure_pa)))
        return k if abs(self.pressures_pa[k] - pressure_pa) <= tolerance_pa else None

    def interpolate(self, pressure_pa):
        """
        Feedforward row for ``pressure_pa`` [Pa] by eq. (6), as a new array [A].

        Raises
        ------
        ValveConfigError
            For a non-finite pressure, or outside the table with ``extrapolation='error'``.

        """
        if not math.isfinite(pressure_pa):
            raise ValveConfigError(f'pressure must be finite, got {pressure_pa!r}')
        p = self.pressures_pa
        if pressure_pa <= p[0] or pressure_pa >= p[-1]:
            outside = pressure_pa < p[0] or pressure_pa > p[-1]
            if outside and self.extrapolation == 'error':
                raise ValveConfigError(f'pressure {pressure_pa:.0f} Pa is outside the table '
                                       f'[{p[0]:.0f}, {p[-1]:.0f}] Pa')
            return self.rows[0 if pressure_pa <= p[0] else -1].copy()
        k = int(np.searchsorted(p, pressure_pa)) - 1
        w = (pressure_pa - p[k]) / (p[k + 1] - p[k])
        return (1.0 - w) * self.rows[k] + w * self.rows[k + 1]

    def extrapolate(self, pressure_pa):
        """
        Return the row for ``pressure_pa`` [Pa], beyond the ends too, as a new array [A].

        Eq. (6) inside; beyond an end the line through the two end rows (one row: that
        row), clipped to the current limit.
        """
        if not math.isfinite(pressure_pa):
            raise ValveConfigError(f'pressure must be finite, got {pressure_pa!r}')
        p, rows = self.pressures_pa, self.rows
        if len(p) == 1 or p[0] <= pressure_pa <= p[-1]:
            return self.interpolate(min(max(pressure_pa, p[0]), p[-1]))
        i, j = (-2, -1) if pressure_pa > p[-1] else (1, 0)
        w = (pressure_pa - p[j]) / (p[j] - p[i])
        row = rows[j] + w * (rows[j] - rows[i])
        if self.current_limit is not None:
            row = np.clip(row, -self.current_limit, self.current_limit)
        return row

    def with_pressure(self, pressure_pa):
        """
        Return a new table with a row added at ``pressure_pa`` [Pa].

        The row is seeded by :meth:`extrapolate`.

        Raises
        ------
        ValveConfigError
            A pressure not finite, below 0 or already a row's.

        """
        if not (math.isfinite(pressure_pa) and pressure_pa >= 0.0):
            raise ValveConfigError(f'a row pressure must be finite and >= 0 Pa, got '
                                   f'{pressure_pa!r}')
        if np.any(self.pressures_pa == pressure_pa):
            raise ValveConfigError(f'the table has a row at {pressure_pa:.0f} Pa already')
        k = int(np.searchsorted(self.pressures_pa, pressure_pa))
        pressures = np.insert(self.pressures_pa, k, pressure_pa)
        rows = np.insert(self.rows, k, self.extrapolate(pressure_pa), axis=0)
        return LookupTable(pressures, rows, self.sample_rate_hz, self.current_limit,
                           self.extrapolation)

    def with_row(self, index, row):
        """Return a new table with row ``index`` replaced by ``row`` [A] (validated)."""
        rows = self.rows.copy()
        row = np.asarray(row, dtype=float)
        if row.shape != (self.n_samples,):
            raise ValveConfigError(f'row must have {self.n_samples} samples, got {row.shape}')
        rows[index] = row
        return LookupTable(self.pressures_pa, rows, self.sample_rate_hz, self.current_limit,
                           self.extrapolation)

    def resampled(self, sample_rate_hz):
        """
        Return the same table at another control rate [Hz].

        Rows are treated as zero-order-held samples of a band-limited signal: resampled by
        linear interpolation at the new sample instants; down-sampling first applies a
        zero-phase moving average over one new period so no content above the new
        Nyquist frequency folds back. Trial length in seconds is preserved.
        """
        if not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0.0):
            raise ValveConfigError(f'sample_rate_hz must be > 0 Hz, got {sample_rate_hz!r}')
        duration = self.n_samples / self.sample_rate_hz
        n_new = max(1, int(round(duration * sample_rate_hz)))
        rows = self.rows
        ratio = self.sample_rate_hz / sample_rate_hz
        if ratio > 1.0:
            width = int(round(ratio))
            if width > 1:
                # A symmetric (odd-length) window keeps the average zero-phase: an even
                # width w becomes w + 1 taps with half weights at both ends.
                if width % 2:
                    kernel = np.ones(width) / width
                else:
                    kernel = np.concatenate([[0.5], np.ones(width - 1), [0.5]]) / width
                half = len(kernel) // 2
                rows = np.array([np.convolve(np.pad(r, (half, half), mode='edge'), kernel,
                                             mode='valid') for r in rows])
        t_old = np.arange(self.n_samples) / self.sample_rate_hz
        t_new = np.arange(n_new) / sample_rate_hz
        new_rows = np.array([np.interp(t_new, t_old, r) for r in rows])
        return LookupTable(self.pressures_pa, new_rows, sample_rate_hz, self.current_limit,
                           self.extrapolation)

    def check_compatible(self, n_samples, sample_rate_hz):
        """Raise unless rows have ``n_samples`` samples at ``sample_rate_hz`` [Hz]."""
        if abs(self.sample_rate_hz - sample_rate_hz) > 1e-9 * sample_rate_hz:
            raise ValveConfigError(f'table rows are sampled at {self.sample_rate_hz} Hz but the '
                                   f'loop runs at {sample_rate_hz} Hz: resample the table')
        if self.n_samples != n_samples:
            raise ValveConfigError(f'table rows have {self.n_samples} samples but the trial '
                                   f'has {n_samples}')

    # -- serialisation ------------------------------------------------------------------

    def to_dict(self):
        """Plain mapping: ``pressures_pa``, ``rows`` (flattened), ``n_samples``, rate."""
        return {'pressures_pa': self.pressures_pa.tolist(),
                'rows': self.rows.reshape(-1).tolist(),
                'n_samples': int(self.n_samples),
                'sample_rate_hz': self.sample_rate_hz}

    @classmethod
    def from_dict(cls, data, **kwargs):
        """Inverse of :meth:`to_dict`; rejects unknown keys and inconsistent sizes."""
        known = {'pressures_pa', 'rows', 'n_samples', 'sample_rate_hz'}
        if not isinstance(data, dict) or set(data) - known or not known <= set(data):
            raise ValveConfigError(f'a table mapping needs exactly the keys {sorted(known)}, '
                                   f'got {sorted(data) if isinstance(data, dict) else data!r}')
        pressures = list(data['pressures_pa'])
        flat = np.asarray(data['rows'], dtype=float).reshape(-1)
        n = int(data['n_samples'])
        if n <= 0 or flat.size != n * len(pressures):
            raise ValveConfigError(f'rows hold {flat.size} values, expected n_samples * '
                                   f'n_pressures = {n} * {len(pressures)}')
        return cls(pressures, flat.reshape(len(pressures), n), float(data['sample_rate_hz']),
                   **kwargs)

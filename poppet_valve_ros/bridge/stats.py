"""Thread-safe counters by cause and a latency ring buffer with median and p99."""

import collections
import threading


class Counters:
    """
    Named event counters, safe to increment from several threads.

    Parameters
    ----------
    names : iterable of str, optional
        Counters that exist (at 0) from the start, so that diagnostics list them.

    """

    def __init__(self, names=()):
        self._lock = threading.Lock()
        self._counts = collections.Counter({name: 0 for name in names})

    def inc(self, name, amount=1):
        """
        Add to one counter.

        Parameters
        ----------
        name : str
            Counter name (created at 0 if new).
        amount : int, optional
            Increment (default 1).

        """
        with self._lock:
            self._counts[name] += amount

    def __getitem__(self, name):
        """Return the value of one counter (0 if never incremented)."""
        with self._lock:
            return self._counts[name]

    def snapshot(self):
        """
        Copy every counter.

        Returns
        -------
        dict of str to int
            Name -> count, sorted by name.

        """
        with self._lock:
            return dict(sorted(self._counts.items()))

    def total(self):
        """Return the sum of every counter (int)."""
        with self._lock:
            return sum(self._counts.values())


class LatencyStats:
    """
    The last ``size`` latencies [s] and their count, median, p99 and maximum.

    Parameters
    ----------
    size : int >= 1, optional
        Number of recent samples kept (default 4096).

    """

    def __init__(self, size=4096):
        if size < 1:
            raise ValueError('size=%r is not >= 1' % (size,))
        self._lock = threading.Lock()
        self._samples = collections.deque(maxlen=int(size))
        self.count = 0

    def add(self, latency_s):
        """
        Record one latency.

        Parameters
        ----------
        latency_s : float
            Latency [s].

        """
        with self._lock:
            self._samples.append(latency_s)
            self.count += 1

    def summary(self):
        """
        Summarise the recent samples.

        Returns
        -------
        dict
            ``count`` (all samples ever), ``median_s``, ``p99_s``, ``max_s`` over the recent
            ones [s] (None when there is none).

        """
        with self._lock:
            data = sorted(self._samples)
            count = self.count
        if not data:
            return {'count': count, 'median_s': None, 'p99_s': None, 'max_s': None}
        return {'count': count, 'median_s': percentile(data, 50.0),
                'p99_s': percentile(data, 99.0), 'max_s': data[-1]}


def percentile(sorted_data, q):
    """
    Return a percentile by linear interpolation between closest ranks (numpy's default).

    Parameters
    ----------
    sorted_data : sequence of float
        Samples in ascending order, at least one.
    q : float within [0, 100]
        Percentile [%].

    Returns
    -------
    float
        The percentile.

    """
    position = (len(sorted_data) - 1) * q / 100.0
    low = int(position)
    high = min(low + 1, len(sorted_data) - 1)
    return sorted_data[low] + (sorted_data[high] - sorted_data[low]) * (position - low)

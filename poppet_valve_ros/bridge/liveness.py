"""CANopen-style liveness of one node from its heartbeats: unknown, alive, lost."""

from poppet_valve_ros.can_codec.frames import DiagCounter


class NodeLiveness:
    """
    Heartbeat monitor of one node.

    Nothing is declared lost before the first heartbeat (status ``unknown``); after it the
    node is ``alive`` until no heartbeat arrived for ``timeout`` seconds, then ``lost``
    until the next heartbeat.

    Parameters
    ----------
    timeout : float > 0
        Silence after which the node is lost [s] (e.g. 3 heartbeat periods of 100 ms).

    Attributes
    ----------
    timeout : float
        As the parameter [s]; may be changed at runtime.
    heartbeat : poppet_valve_ros.can_codec.frames.Heartbeat or None
        Last heartbeat.
    diag : dict of str to int
        Last value of each multiplexed heartbeat counter (DBC signal name -> value).
    losses : int
        Times the node was declared lost.
    reboots : int
        Changes of ``boot_id`` seen.
    lost_at : float or None
        Monotonic time of the latest loss declaration [s].

    """

    def __init__(self, timeout):
        self.timeout = float(timeout)
        self.heartbeat = None
        self.diag = {}
        self.losses = 0
        self.reboots = 0
        self.lost_at = None
        self._last = None
        self._lost = False

    @property
    def status(self):
        """``'unknown'`` (no heartbeat yet), ``'alive'`` or ``'lost'`` (str)."""
        if self._last is None:
            return 'unknown'
        return 'lost' if self._lost else 'alive'

    def age(self, now):
        """Return the time since the last heartbeat [s], None before the first (float)."""
        return None if self._last is None else now - self._last

    def on_heartbeat(self, heartbeat, now):
        """
        Record a VALID heartbeat.

        Parameters
        ----------
        heartbeat : poppet_valve_ros.can_codec.frames.Heartbeat
            The frame.
        now : float
            Monotonic receive time [s].

        Returns
        -------
        str or None
            ``'first'``, ``'recovered'`` (after lost), ``'rebooted'`` (boot_id changed) or
            None.

        """
        previous = self.heartbeat
        was_lost = self._lost
        self.heartbeat = heartbeat
        self._last = now
        self._lost = False
        self.diag[DiagCounter(heartbeat.diag_select).name.lower()] = heartbeat.diag_value
        if previous is None:
            return 'first'
        if heartbeat.boot_id != previous.boot_id:
            self.reboots += 1
            return 'rebooted'
        return 'recovered' if was_lost else None

    def check(self, now):
        """
        Declare the node lost if its heartbeats stopped.

        ``now`` is the monotonic time [s].

        Returns
        -------
        bool
            True exactly when the node is declared lost by this call.

        """
        if self._last is None or self._lost or now - self._last <= self.timeout:
            return False
        self._lost = True
        self.losses += 1
        self.lost_at = now
        return True

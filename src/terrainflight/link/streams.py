"""PX4's default telemetry rates per link mode, and the per-link schedule that SET_MESSAGE_INTERVAL changes.

Rates from PX4's ``Mavlink::configure_streams_to_default``
(``src/modules/mavlink/mavlink_main.cpp``) for the streams the SITL sends;
``GPS_RAW_INT`` is "unlimited" on an onboard link (every GPS sample), here
the GPS rate ``GPS_RATE_HZ``. ``HEARTBEAT`` is 1 Hz and ``MISSION_CURRENT``
1 Hz on every link (PX4 sends them outside the stream table).
"""

from __future__ import annotations

import math

GPS_RATE_HZ = 10.0
"""Rate of the simulated GPS receiver [Hz]."""
RATES_HZ: dict[str, dict[str, float]] = {
    "onboard": {
        "ATTITUDE": 100.0,
        "ATTITUDE_QUATERNION": 50.0,
        "BATTERY_STATUS": 0.5,
        "ESC_INFO": 10.0,
        "ESC_STATUS": 10.0,
        "ESTIMATOR_STATUS": 1.0,
        "EXTENDED_SYS_STATE": 5.0,
        "GLOBAL_POSITION_INT": 50.0,
        "GPS_RAW_INT": GPS_RATE_HZ,
        "HOME_POSITION": 0.5,
        "LOCAL_POSITION_NED": 30.0,
        "ODOMETRY": 30.0,
        "SYS_STATUS": 5.0,
        "HEARTBEAT": 1.0,
        "MISSION_CURRENT": 1.0,
    },
    "normal": {
        "ATTITUDE": 15.0,
        "BATTERY_STATUS": 0.5,
        "ESC_INFO": 1.0,
        "ESC_STATUS": 1.0,
        "ESTIMATOR_STATUS": 0.5,
        "EXTENDED_SYS_STATE": 1.0,
        "GLOBAL_POSITION_INT": 5.0,
        "GPS_RAW_INT": 1.0,
        "HOME_POSITION": 0.5,
        "LOCAL_POSITION_NED": 1.0,
        "SYS_STATUS": 1.0,
        "HEARTBEAT": 1.0,
        "MISSION_CURRENT": 1.0,
    },
}
"""PX4's default rates [Hz] of the streams the SITL sends, per link mode (absent = off)."""
SENDABLE = frozenset().union(*(set(r) for r in RATES_HZ.values()))
"""Every stream the SITL can send (``SET_MESSAGE_INTERVAL`` can switch any of them on)."""
MAX_RATE_HZ = 250.0
"""Highest rate a stream can be set to (the SITL's 50 Hz step sends at most once per step) [Hz]."""


class StreamSchedule:
    """Which streams one link sends and when the next one of each is due.

    Parameters
    ----------
    mode : str
        ``onboard`` or ``normal`` (PX4's link modes).
    """

    def __init__(self, mode: str = "onboard") -> None:
        if mode not in RATES_HZ:
            raise ValueError(f"link mode {mode!r}: one of {', '.join(RATES_HZ)}")
        self.mode = mode
        self.rates: dict[str, float] = dict(RATES_HZ[mode])
        self._next: dict[str, float] = dict.fromkeys(self.rates, 0.0)

    def due(self, t: float) -> list[str]:
        """Streams due at time ``t`` [s]; each is rescheduled one period on."""
        out = []
        for name, rate in self.rates.items():
            if rate <= 0:
                continue
            nxt = self._next.get(name, 0.0)
            if t >= nxt - 1e-9:
                period = 1.0 / rate
                nxt += period
                self._next[name] = nxt if nxt > t else t + period
                out.append(name)
        return out

    def set_interval(self, name: str, interval_us: float, t: float) -> bool:
        """``MAV_CMD_SET_MESSAGE_INTERVAL``: -1 stops, 0 restores PX4's default, else the period [us].

        Returns False for a stream the SITL does not send or a nonsensical interval.
        """
        if name not in SENDABLE or not math.isfinite(interval_us):
            return False
        if interval_us == 0:
            rate = RATES_HZ[self.mode].get(name, 0.0)
        elif interval_us < 0:
            if interval_us != -1:
                return False
            rate = 0.0
        else:
            rate = min(1e6 / interval_us, MAX_RATE_HZ)
        self.rates[name] = rate
        self._next[name] = t
        return True

    def interval_us(self, name: str) -> int:
        """``MESSAGE_INTERVAL.interval_us`` of a stream (-1 when off, 0 when never sent)."""
        if name not in SENDABLE:
            return 0
        rate = self.rates.get(name, 0.0)
        return -1 if rate <= 0 else round(1e6 / rate)

"""Pure DJI Tello SDK client core (SDK 2.0 / 3.0 text protocol), no sockets.

Fed with datagrams and ``now``; returns datagrams to send. The asyncio shell
(:mod:`aircap.flight.tello_link`) owns the sockets. We do not use djitellopy: it binds ports
8889/8890 on all addresses with module-level sockets, so it cannot fly two Tellos (or reach
emulators on 127.0.0.2, 127.0.0.3...) from one host.

* Commands that answer (``command``, ``takeoff``, ``land``, ``battery?``...) go one at a
  time (replies carry no id): each waits for ``ok`` / ``error ...`` / a value, with a timeout
  and retries; the outcome is a :class:`CommandResult`.
* ``rc a b c d`` has no reply and is never queued: the latest one is sent at once.
* Keep-alive: the Tello lands after 15 s without a command, so if nothing was sent for
  ``keepalive_s`` the core sends ``command`` (answered ``ok``, harmless).
* State strings (``pitch:%d;roll:%d;...;\\r\\n``) are parsed into a dict of numbers;
  malformed ones are dropped and counted.

Axes: the Tello's ``rc`` shares are a = right(+)/left(-), b = forward(+)/back(-),
c = up(+)/down(-), d = yaw clockwise(+). Our velocities are heading-frame FLU (y left,
yaw rate counter-clockwise), so a = -vy, d = -yaw_rate, scaled by the configured maxima.
This module is the only place the Tello's axes appear.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

from aircap.flight.config import TelloConfig

STATE_INT_KEYS = ("pitch", "roll", "yaw", "vgx", "vgy", "vgz", "templ", "temph", "tof", "h",
                  "bat", "time", "mid", "x", "y", "z")
STATE_FLOAT_KEYS = ("baro", "agx", "agy", "agz")
REQUIRED_STATE_KEYS = ("pitch", "roll", "yaw", "bat", "h")


def velocity_to_rc(v_heading_flu_m_s, yaw_rate_rad_s: float, max_speed_m_s: float,
                   max_yaw_rate_rad_s: float) -> tuple[int, int, int, int]:
    """Heading-frame FLU velocity (m/s) and CCW yaw rate (rad/s) -> rc shares (a, b, c, d).

    Each share is clamped to -100..100; a non-finite input gives 0 on that axis (hover).
    """

    def share(v: float, vmax: float) -> int:
        if not math.isfinite(v):
            return 0
        return int(max(-100, min(100, round(100.0 * v / vmax))))

    vx, vy, vz = v_heading_flu_m_s
    return (share(-vy, max_speed_m_s), share(vx, max_speed_m_s), share(vz, max_speed_m_s),
            share(-yaw_rate_rad_s, max_yaw_rate_rad_s))


def rc_to_velocity(rc, max_speed_m_s: float, max_yaw_rate_rad_s: float):
    """Inverse of :func:`velocity_to_rc` (for emulators and tests)."""
    a, b, c, d = rc
    k = max_speed_m_s / 100.0
    return (b * k, -a * k, c * k), -d * max_yaw_rate_rad_s / 100.0


def parse_state(text: str) -> dict | None:
    """One Tello state string -> dict (ints and floats), or None when malformed."""
    text = text.strip()
    if not text:
        return None
    out: dict = {}
    for part in text.split(";"):
        if not part:
            continue
        key, sep, val = part.partition(":")
        if not sep or not key:
            return None
        try:
            if key == "mpry":
                out[key] = tuple(int(v) for v in val.split(","))
            elif key in STATE_INT_KEYS:
                out[key] = int(val)
            else:
                out[key] = float(val)
        except ValueError:
            return None
        if key != "mpry" and not math.isfinite(float(out[key])):
            return None
    if any(k not in out for k in REQUIRED_STATE_KEYS):
        return None
    return out


@dataclass(frozen=True)
class CommandResult:
    text: str
    ok: bool
    reply: str  # "ok", "error ...", a value, or "timeout"
    t_s: float


@dataclass
class _Pending:
    text: str
    timeout_s: float
    retries_left: int
    sent_at: float = math.nan


@dataclass
class TelloCounters:
    sent: int = 0
    replies: int = 0
    timeouts: int = 0
    retries: int = 0
    unexpected_replies: int = 0
    states: int = 0
    bad_states: int = 0
    keepalives: int = 0
    send_errors: int = 0  # datagrams the socket refused (OSError): the client's retries cover them


@dataclass
class TelloClient:
    """Command/state state machine for one Tello."""

    cfg: TelloConfig = field(default_factory=TelloConfig)
    counters: TelloCounters = field(default_factory=TelloCounters)

    def __post_init__(self):
        self._queue: deque[_Pending] = deque(maxlen=32)
        self._current: _Pending | None = None
        self._out: list[bytes] = []
        self._results: deque[CommandResult] = deque(maxlen=64)
        self._last_sent = -math.inf
        self.state: dict | None = None
        self.state_t_s = -math.inf

    # -------------------------------------------------------------- inputs
    def send(self, text: str, timeout_s: float | None = None, retries: int | None = None) -> None:
        """Queue a command that expects a reply."""
        self._queue.append(_Pending(text, timeout_s or self.cfg.command_timeout_s,
                                    self.cfg.command_retries if retries is None else retries))

    def clear_queue(self) -> None:
        self._queue.clear()

    def rc(self, now: float, shares: tuple[int, int, int, int]) -> None:
        a, b, c, d = (int(max(-100, min(100, s))) for s in shares)
        self._emit(now, f"rc {a} {b} {c} {d}")

    def receive_reply(self, now: float, data: bytes) -> None:
        try:
            text = data.decode("ascii", errors="strict").strip()
        except UnicodeDecodeError:
            self.counters.unexpected_replies += 1
            return
        self.counters.replies += 1
        cur = self._current
        if cur is None:  # a late reply to a command that already timed out
            self.counters.unexpected_replies += 1
            return
        ok = not text.lower().startswith("error")
        self._results.append(CommandResult(cur.text, ok, text, now))
        self._current = None

    def receive_state(self, now: float, data: bytes) -> dict | None:
        try:
            st = parse_state(data.decode("ascii"))
        except UnicodeDecodeError:
            st = None
        if st is None:
            self.counters.bad_states += 1
            return None
        self.counters.states += 1
        self.state, self.state_t_s = st, now
        return st

    # -------------------------------------------------------------- outputs
    def poll(self, now: float) -> list[bytes]:
        """Advance timers; return the datagrams to send now."""
        cur = self._current
        if cur is not None and now - cur.sent_at >= cur.timeout_s:
            if cur.retries_left > 0:
                cur.retries_left -= 1
                self.counters.retries += 1
                cur.sent_at = now
                self._emit(now, cur.text)
            else:
                self.counters.timeouts += 1
                self._results.append(CommandResult(cur.text, False, "timeout", now))
                self._current = None
        if self._current is None and self._queue:
            self._current = self._queue.popleft()
            self._current.sent_at = now
            self._emit(now, self._current.text)
        if self._current is None and now - self._last_sent >= self.cfg.keepalive_s:
            self.counters.keepalives += 1
            self._current = _Pending("command", self.cfg.command_timeout_s, 0, now)
            self._emit(now, "command")
        out, self._out = self._out, []
        return out

    def results(self) -> list[CommandResult]:
        out = list(self._results)
        self._results.clear()
        return out

    @property
    def busy(self) -> bool:
        return self._current is not None or bool(self._queue)

    def state_age(self, now: float) -> float:
        return now - self.state_t_s

    def next_deadline(self, now: float) -> float:
        """When poll() next has something to do (for the shell's timer)."""
        t = self._last_sent + self.cfg.keepalive_s
        if self._current is not None:
            t = min(t, self._current.sent_at + self._current.timeout_s)
        if self._queue and self._current is None:
            t = now
        return t

    def _emit(self, now: float, text: str) -> None:
        self._out.append(text.encode("ascii"))
        self._last_sent = now
        self.counters.sent += 1

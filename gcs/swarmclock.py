"""The swarm's clock as seen from a ground station: offset and rate learnt from timestamps.

Agents stamp their messages with their autopilot's UNIX time. In flight that is GPS time,
possibly offset from the ground station's clock; under the SITL's ``--speedup S`` it runs S
times faster than the wall clock. Commands must be stamped, and received messages judged, on
*that* clock (agents refuse commands more than 1 s old or 0.5 s ahead, in their time), so the
GCS keeps a model ``swarm = offset + rate * wall`` fitted to the timestamps it observes.

The fit:

* rate: least squares of the observed timestamps against the wall clock over a sliding window
  (about 5 wall seconds). Latency jitter is additive noise on the timestamps, so the slope is
  unbiased; until the window spans :attr:`SwarmClockConfig.min_span_s` the previous rate (1 at
  first) is used.
* offset: the *upper envelope* of the window, ``max(t_i - rate * w_i)``. Transport only ever
  delays a message, so the least delayed one is the best witness of the swarm's time; the
  envelope makes :meth:`SwarmClock.now` track the newest timestamps with ~0 latency and never
  run behind a timestamp it has seen.

Trust: the caller observes only authenticated timestamps (a forgery must never move the
clock), and this class refuses to be pulled backwards: an observation far below the estimate
(a replayed message, a straggler) is ignored; one far above restarts the fit (the estimate was
behind -- e.g. it was bootstrapped from a replay). If only "old" observations arrive for
:attr:`SwarmClockConfig.resync_s` (the swarm's clock really went back, e.g. a restarted SITL),
the fit restarts from them.

Pure apart from the injected ``wall`` clock, and thread-safe (Zenoh callbacks observe, the
operator's thread stamps commands).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class SwarmClockConfig:
    """Tuning of the fit. Durations marked *wall* are on the wall clock, others on the swarm's."""

    window_s: float = 5.0  # wall: observations kept for the rate fit
    min_span_s: float = 0.5  # wall: a shorter window keeps the previous rate
    max_points: int = 2000  # bound on memory whatever the message rate
    jump_s: float = 2.0  # swarm: an observation further than this from the estimate is a jump...
    jump_wall_s: float = 0.5  # wall: ...or further than this times the rate (fast clocks jitter more)
    resync_s: float = 3.0  # wall: only old observations for this long -> the swarm's clock went back
    min_rate: float = 1e-3
    max_rate: float = 1e4


class SwarmClock:
    """UNIX time on the swarm's clock, estimated from observed message timestamps.

    ``wall``: a monotonic clock in seconds (``time.monotonic``). ``fallback``: the time used
    before any observation (``time.time``: in flight the autopilots' GPS time is close to it).
    """

    def __init__(
        self,
        wall: Callable[[], float] = time.monotonic,
        *,
        fallback: Callable[[], float] = time.time,
        config: SwarmClockConfig | None = None,
    ) -> None:
        self.config = config or SwarmClockConfig()
        self._wall = wall
        self._fallback = fallback
        self._lock = threading.Lock()
        self._points: deque[tuple[float, float]] = deque(maxlen=self.config.max_points)
        self._rate = 1.0
        self._intercept = 0.0  # swarm time at wall 0: now = intercept + rate * wall
        self._fitted = False  # the rate comes from a fit over >= min_span_s
        self._behind_since: float | None = None  # wall time old observations started
        self.jumps = 0  # fits restarted (forward jumps and resyncs): worth a look if it grows
        self.ignored = 0  # observations refused as too old

    # ------------------------------------------------------------------ queries
    def now(self) -> float:
        """The swarm's UNIX time now, in seconds (``fallback()`` before any observation)."""
        with self._lock:
            if not self._points:
                return self._fallback()
            return self._intercept + self._rate * self._wall()

    def __call__(self) -> float:
        """Same as :meth:`now`, so the clock can be passed where a ``time.time`` is expected."""
        return self.now()

    @property
    def rate(self) -> float:
        """Swarm seconds per wall second (the SITL's speedup; 1 in flight)."""
        with self._lock:
            return self._rate

    @property
    def synced(self) -> bool:
        """True once the rate comes from observations spanning ``min_span_s`` wall seconds."""
        with self._lock:
            return self._fitted

    @property
    def observed(self) -> bool:
        """True once a timestamp was observed (``now`` no longer the fallback)."""
        with self._lock:
            return bool(self._points)

    # ------------------------------------------------------------------ updates
    def observe(self, t_msg_s: float) -> bool:
        """Take one authenticated timestamp (UNIX s, swarm clock). False if it was ignored."""
        w = self._wall()
        t = float(t_msg_s)
        cfg = self.config
        with self._lock:
            if self._points:
                err = t - (self._intercept + self._rate * w)
                tol = max(cfg.jump_s, cfg.jump_wall_s * self._rate)
                if err > tol:
                    self._restart(w, t)  # authentic timestamps are never from the future: we were behind
                    return True
                if err < -tol:
                    if self._behind_since is None:
                        self._behind_since = w
                    if w - self._behind_since < cfg.resync_s:
                        self.ignored += 1
                        return False
                    self._restart(w, t)  # persistently behind: the swarm's clock really went back
                    return True
            self._behind_since = None
            self._points.append((w, t))
            while len(self._points) > 2 and w - self._points[0][0] > cfg.window_s:
                self._points.popleft()
            self._fit()
            return True

    def shift(self, delta_s: float) -> None:
        """Move the clock by ``delta_s`` keeping its rate (the ground station changed the agent
        whose clock it follows: the new one is ``delta_s`` ahead of the old)."""
        with self._lock:
            self._points = deque(((w, t + delta_s) for w, t in self._points), maxlen=self.config.max_points)
            self._intercept += delta_s
            self._behind_since = None

    def reset(self) -> None:
        """Forget every observation (``now`` falls back until the next one)."""
        with self._lock:
            self._points.clear()
            self._rate, self._fitted, self._behind_since = 1.0, False, None

    def _restart(self, w: float, t: float) -> None:
        # Keep the rate: a jump moves the offset; the speedup rarely changes with it.
        self.jumps += 1
        self._points.clear()
        self._points.append((w, t))
        self._behind_since = None
        self._fitted = False
        self._fit()

    def _fit(self) -> None:
        pts = self._points
        cfg = self.config
        if len(pts) >= 2 and pts[-1][0] - pts[0][0] >= cfg.min_span_s:
            n = len(pts)
            w0, t0 = pts[0]  # centre on the first point: UNIX seconds squared lose precision
            mw = sum(p[0] - w0 for p in pts) / n
            mt = sum(p[1] - t0 for p in pts) / n
            sww = sum((p[0] - w0 - mw) ** 2 for p in pts)
            swt = sum((p[0] - w0 - mw) * (p[1] - t0 - mt) for p in pts)
            if sww > 0:
                self._rate = min(cfg.max_rate, max(cfg.min_rate, swt / sww))
                self._fitted = True
        rate = self._rate
        self._intercept = max(t - rate * w for w, t in pts)

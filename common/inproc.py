"""Lockstep in one process: the sim's `LockstepDriver`, with the services ticked by hand.

Across processes (common/clock.py, common/service.py) the sim publishes `clock` for a
physics step, every service due at that step waits for its synced inputs
(`Service._wait_synced`), runs `run_tick` and acks, and the sim goes on once every due
service has acked. `InProcessDriver` takes the driver's place in the sim service (it has
the same `tick(step) -> TickResult`) and, at each step, runs the due services one after
the other on the in-process bus (common/membus.py: delivery is immediate), in the given
order: producers before their consumers, so that a service's synced inputs already hold
its producers' messages of that step when it ticks. Each service sees the same `Tick`
(its own tick count, the step's sim time, the step) as it would across processes.

What a service sees at a step, as across processes:
- an input synced across processes (`sync_hz`): its producer's message of its newest
  tick at or before the step (the producer ticked earlier in the step, or before);
- an input that does not wait (no `sync_hz`): the newest message there was when the
  step's clock went out, i.e. from earlier steps (or the sim's state of this step,
  published before the clock), never one a fellow service publishes at this step: the
  driver takes those inputs' messages before the first service ticks and freezes them
  (`Input.frozen`) while the step's services run. Across processes a producer of the
  same step loses that race unless it is faster than the consumer's poll (measured in
  docs/policy.md, "In-process evaluation").
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

from .clock import Schedule, TickResult
from .messages import CLOCK, Clock
from .service import Service, Tick


class InProcessDriver:
    """Ticks `services` (in this order) at their schedules over the physics steps; the
    `LockstepDriver` interface the sim service uses. `after_step(step)` runs once all
    due services have ticked (e.g. to stop the sim on a wall-clock timeout)."""

    def __init__(
        self,
        bus: Any,
        physics_hz: int,
        services: Sequence[Service[Any]],
        after_step: Callable[[int], None] | None = None,
    ) -> None:
        self.physics_hz = physics_hz
        self.dt_ns = 1_000_000_000 // physics_hz
        self.services = list(services)
        self._schedules = [Schedule(s.cfg.rate_hz, physics_hz) for s in self.services]
        self._clock = bus.publisher(CLOCK)
        self._msg = Clock()
        self._after_step = after_step
        #: per service: ticks with a synced input short of its producer's message (across
        #: processes: a wait of lockstep_timeout_s, then a tick with the older message)
        self.unsynced: dict[str, int] = {s.name: 0 for s in self.services}
        self.timeouts: dict[str, int] = {s.name: 0 for s in self.services}
        #: the order of the ticks, (step, service name), kept when `trace` is a list
        self.trace: list[tuple[int, str]] | None = None

    def wait_for_services(self, timeout_s: float = 0.0, settle_s: float = 0.0,
                          stop: Callable[[], bool] = lambda: False) -> set[str]:  # fmt: skip
        """Every service is here already: nothing to wait for."""
        return set()

    def due(self, step: int) -> list[str]:
        return [s.name for s, sch in zip(self.services, self._schedules, strict=True)
                if sch.is_tick(step)]  # fmt: skip

    def tick(self, step: int) -> TickResult:
        """Publish the clock for `step`, then run every service due at it, in order."""
        self._msg.step[...] = step
        self._msg.dt_ns[...] = self.dt_ns
        sim_ns = step * self.dt_ns
        self._clock.put(self._msg, sim_ns=sim_ns)
        due = [svc for svc, sch in zip(self.services, self._schedules, strict=True)
               if sch.is_tick(step)]  # fmt: skip
        # an input that does not wait sees what was there when the clock went out
        free = [inp for svc in due for inp in svc.inputs if inp.sync is None]
        for inp in free:
            inp.poll()
            inp.frozen = True
        try:
            for svc in due:
                tick = Tick(svc.ticks, sim_ns, time.time_ns(), step)
                if svc._wait_synced(tick, self.dt_ns, wait=False):
                    self.unsynced[svc.name] += 1
                svc.run_tick(tick, None)
                if self.trace is not None:
                    self.trace.append((step, svc.name))
        finally:
            for inp in free:
                inp.frozen = False
        if self._after_step is not None:
            self._after_step(step)
        return TickResult(step, ())


__all__ = ["InProcessDriver"]

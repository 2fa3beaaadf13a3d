"""An asynchronous control loop with real-time chunking.

A robot executes one action per control period. `RealTimeController` keeps the current chunk in a
queue and, once `execution_horizon` of its actions have executed, asks the policy for the next
chunk on the policy's device thread while the robot goes on executing the current one. The next
chunk is guided towards what the current one still plans (`Policy.act`'s `prev_actions`,
docs/REFERENCE.md §9.5), with the inference delay d measured in control periods from the
previous requests, so the switch to it does not jump:

    from worldtokens import Policy, RealTimeController
    controller = RealTimeController(Policy("my-policy.wt.safetensors"), control_hz=20, execution_horizon=4)
    controller.run(observe, execute, seconds=30)        # observe() -> act kwargs; execute(action)

or, in a loop of your own that keeps the rate, `action = controller.step(observation)` once per
control period. `misses` counts the periods in which the chunk ran out before the next one arrived
(the last action is held); `delays` lists each chunk's measured delay in periods; `executed` the
actions returned, one per period; `history` each chunk with the period it was requested in (its
row i is for period + i).
"""

import math
import threading
import time


class RealTimeController:
    """The current chunk, executed one action per `step`, and the next one computed meanwhile.

    `policy`: a `worldtokens.Policy`. `control_hz`: the robot's rate. `execution_horizon` (s):
    the actions of a chunk executed before the next is requested (1 ≤ s ≤ H); the next chunk is
    guided on the rows the current one still plans, up to the prefix horizon H − s.
    `guided=False` requests plain chunks (to compare). `prefix_schedule` and `max_guidance` are
    `Policy.act`'s. `clock` and `sleep` drive `run` (a fake robot clock in tests).
    """

    def __init__(self, policy, control_hz, execution_horizon, guided=True, prefix_schedule="exp",
                 max_guidance=5.0, clock=time.monotonic, sleep=time.sleep):
        horizon = policy.metadata["action_horizon"]
        if not 1 <= int(execution_horizon) <= horizon:
            raise ValueError(f"execution_horizon is {execution_horizon}; it must be 1 to {horizon} (the chunk's rows)")
        if not control_hz > 0:
            raise ValueError(f"control_hz is {control_hz}; it must be positive")
        self.policy = policy
        self.horizon = horizon
        self.period = 1.0 / float(control_hz)
        self.execution_horizon = int(execution_horizon)
        self.guided = guided
        self.prefix_schedule = prefix_schedule
        self.max_guidance = float(max_guidance)
        self.clock = clock
        self.sleep = sleep
        self.reset()

    def reset(self):
        """Forget the chunk (a new episode). A chunk still in flight is waited for and dropped."""
        self.wait()
        self._chunk = None
        self._index = 0
        self._tick = 0
        self._pending = None
        self.misses = 0
        self.delays = []
        self.executed = []
        self.history = []

    def _act(self, obs, prev=None, delay=0):
        """One chunk for `obs`, guided towards `prev` (the rows the current chunk still plans)."""
        kwargs = dict(obs)
        images, instruction = kwargs.pop("images"), kwargs.pop("instruction")
        if prev is not None and len(prev) and self.guided:
            kwargs.update(prev_actions=prev, inference_delay=delay,
                          prefix_horizon=min(len(prev), self.horizon - self.execution_horizon),
                          prefix_schedule=self.prefix_schedule, max_guidance=self.max_guidance)
        return self.policy.act(images, instruction, **kwargs)

    def _request(self, obs, prev, delay):
        """Start computing the next chunk on a thread; the step releases the GIL while it runs."""
        box = {}

        def work():
            try:
                box["chunk"] = self._act(obs, prev, delay)
            except BaseException as e:  # noqa: BLE001 - raised on the control thread
                box["error"] = e

        thread = threading.Thread(target=work, name="worldtokens-realtime", daemon=True)
        thread.start()
        self._pending = (thread, box, self._tick)

    def wait(self):
        """Block until the chunk in flight, if any, has arrived (it is used by the next `step`)."""
        pending = getattr(self, "_pending", None)
        if pending is not None:
            pending[0].join()

    @property
    def in_flight(self):
        """Whether a chunk is being computed."""
        return self._pending is not None

    @property
    def periods_in_flight(self):
        """Control periods since the chunk in flight was requested (None when none is)."""
        return None if self._pending is None else self._tick - self._pending[2]

    def _delay_estimate(self):
        """d for the next request: the longest of the last three measured delays (1 before any)."""
        return max(self.delays[-3:], default=1)

    def step(self, obs):
        """One control period: the action (A,) to execute now. `obs` holds `Policy.act`'s
        arguments (`images`, `instruction`, and `state` … as needed), for a request this period
        may make. The first call computes the first chunk and waits for it."""
        self._tick += 1
        if self._pending is not None and not self._pending[0].is_alive():
            _, box, asked = self._pending
            self._pending = None
            if "error" in box:
                raise box["error"]
            # The periods since the request executed the current chunk's actions: the new chunk's
            # first rows are for those periods, so execution goes on from the row after them.
            elapsed = self._tick - asked
            self.delays.append(elapsed)
            self._chunk, self._index = box["chunk"], min(elapsed, self.horizon)
            self.history.append((asked, self._chunk))
        if self._chunk is None:
            self._chunk, self._index = self._act(obs), 0
            self.history.append((self._tick, self._chunk))
        if self._pending is None and self._index >= self.execution_horizon:
            self._request(obs, self._chunk[self._index:], self._delay_estimate())
        if self._index < self.horizon:
            action = self._chunk[self._index]
            self._index += 1
        else:
            self.misses += 1
            action = self._chunk[-1]
        self.executed.append(action)
        return action

    def run(self, observe, execute, seconds=None, periods=None):
        """Drive the robot at `control_hz`: every period `execute(self.step(observe()))`, for
        `seconds` or `periods` (at least one must be given). Returns the missed deadlines."""
        if seconds is None and periods is None:
            raise ValueError("give seconds or periods")
        total = periods if periods is not None else math.ceil(seconds / self.period)
        start = self.clock()
        for k in range(total):
            execute(self.step(observe()))
            delay = start + (k + 1) * self.period - self.clock()
            if delay > 0:
                self.sleep(delay)
        return self.misses

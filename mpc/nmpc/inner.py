"""The NMPC's inner loops (``NMPCOptions.inner``): what the controller commands at
every control step between its samples, each an object over the controller's
sample (:meth:`~mpc.nmpc.NMPCController.solve_sample`).

- :class:`SampleHold` (``"none"``): one sample per call; the simulator holds it with
  its rate for ``dt`` (the controller's ``sample_time``).
- :class:`PlanLoop` (``"plan"``): a sample every ``dt``; at every call, the plan's
  winch trajectory ``theta_k + v_k (t - t_k)`` and valve voltage through the safety
  filter (:func:`~mpc.nmpc.safety.plan_filter`).
- :class:`TensionLoop` (``"tension"``): a sample every ``dt``; at every call, the
  pulley angles that give the planned tension (interpolated between the plan's
  stages 0 and 1) at the measured state, by the inverse cable law, and their rate.

The running sample is a :class:`PlannedSample`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from cpppms_ocp.compiled import BufferedFunction

from ..protocols import ControlCommand
from .safety import inner_loop, plan_filter

__all__ = ["INNER_LOOP_CLASSES", "InnerLoop", "PlanLoop", "PlannedSample", "SampleHold",
           "TensionLoop"]  # fmt: skip


@dataclass(frozen=True)
class PlannedSample:
    """The NMPC sample an inner loop runs on.

    Attributes
    ----------
    t : float
        Its time (s).
    command : ControlCommand
        Its command: the winch angles at ``t``, the planned rates, valve voltage,
        pressure reference, stage-1 tensions, the solver's status and time.
    tensions_start : ndarray (5,)
        The plan's tensions at stage 0 (N; the tension loop interpolates from them).
    pressure_start : float
        The measured pressure at ``t`` (Pa).
    """

    t: float
    command: ControlCommand
    tensions_start: np.ndarray
    pressure_start: float


class InnerLoop:
    """Interface of an inner loop (module docstring).

    Parameters
    ----------
    controller : NMPCController
        The controller whose samples it runs on.
    """

    #: the simulator holds the commands for this long (s); None: every control step
    sample_time: float | None = None

    def __init__(self, controller):
        self.ctrl = controller
        self.reset()

    def reset(self) -> None:
        """Forget the running sample."""
        self.sample: PlannedSample | None = None

    def due(self, t: float) -> bool:
        """A new sample is due at ``t`` (none yet, or ``dt`` after the last)."""
        return self.sample is None or t >= self.sample.t + self.ctrl.dt - 1e-9

    def _new_sample(self, t, x, reference) -> PlannedSample:
        cmd = self.ctrl.solve_sample(t, x, reference)
        self.sample = PlannedSample(
            t=t, command=cmd, tensions_start=self.ctrl.plan_tensions(0),
            pressure_start=float(x[8]),
        )  # fmt: skip
        return self.sample

    def step(self, t: float, x: np.ndarray, reference) -> ControlCommand:
        """The command at ``t`` from the (checked) state ``x``."""
        raise NotImplementedError


class SampleHold(InnerLoop):
    """``inner="none"``: each call is one sample.

    Parameters
    ----------
    controller : NMPCController
        The controller whose samples it runs on.
    """

    def __init__(self, controller):
        super().__init__(controller)
        self.sample_time = controller.dt

    def step(self, t, x, reference) -> ControlCommand:
        return self.ctrl.solve_sample(t, x, reference)


class PlanLoop(InnerLoop):
    """``inner="plan"``: the plan's winch trajectory through the safety filter.

    Parameters
    ----------
    controller : NMPCController
        The controller whose samples it runs on.
    """

    def __init__(self, controller):
        super().__init__(controller)
        self._filter = BufferedFunction(plan_filter(controller.model, controller.options))

    def reset(self) -> None:
        super().reset()
        self._t_last: float | None = None

    def step(self, t, x, reference) -> ControlCommand:
        t0 = time.perf_counter()
        if self.due(t):
            if self.sample is not None:  # the winch state now, from the running plan
                c = self.sample.command
                theta = self._filter(x, c.theta + c.dtheta * (t - self.sample.t), c.dtheta, c.U,
                                     0.0, self.ctrl.kappa)[0]  # fmt: skip
                self.ctrl.set_winch_state(theta)
            self._new_sample(t, x, reference)
        s = self.sample
        c = s.command
        # the control interval, from the calls (the first interval: none assumed)
        delta = t - self._t_last if self._t_last is not None and t > self._t_last else 0.0
        self._t_last = t
        theta, dtheta, U, T = self._filter(
            x, c.theta + c.dtheta * (t - s.t), c.dtheta, c.U, delta, self.ctrl.kappa
        )
        solved = t == s.t
        return ControlCommand(
            theta=theta,
            dtheta=dtheta,
            U=float(U[0]),
            w=np.full(4, np.nan),
            pressure_ref=c.pressure_ref,
            tensions=T,
            status=c.status,
            solve_time=c.solve_time if solved else time.perf_counter() - t0,
            diagnostics={"solved": np.array([1.0 if solved else 0.0])},
        )


class TensionLoop(InnerLoop):
    """``inner="tension"``: the planned tensions by the inverse cable law.

    Parameters
    ----------
    controller : NMPCController
        The controller whose samples it runs on.
    """

    def __init__(self, controller):
        super().__init__(controller)
        self._inner = BufferedFunction(inner_loop(controller.model, controller.options))

    def step(self, t, x, reference) -> ControlCommand:
        t0 = time.perf_counter()
        if self.due(t):
            self._new_sample(t, x, reference)
        s = self.sample
        c = s.command
        frac = min(max((t - s.t) / self.ctrl.dt, 0.0), 1.0)
        # the plan's tensions, projected on the bounds: the plant's tensions stay within
        # them up to the inner loop's own error even where a plan overshoots them
        p = self.ctrl.model.params
        margin = self.ctrl.options.tension_margin
        T0, T1 = s.tensions_start, c.tensions
        T_cmd = np.clip(T0 + frac * (T1 - T0), p.f_min + margin, p.f_max - margin)
        P0, P1 = s.pressure_start, c.pressure_ref
        P_plan = float(np.clip(P0 + frac * (P1 - P0), p.P_min, p.P_max))
        theta, dtheta, U = self._inner(x, T_cmd, c.U, P_plan, self.ctrl.kappa)
        self.ctrl.set_winch_state(theta)  # the winch state the next solve starts from
        return ControlCommand(
            theta=theta,
            dtheta=dtheta,
            U=float(U[0]),
            w=np.full(4, np.nan),
            pressure_ref=P1,
            tensions=T_cmd,
            status=c.status,
            solve_time=c.solve_time if frac == 0.0 else time.perf_counter() - t0,
            diagnostics={"solved": np.array([1.0 if frac == 0.0 else 0.0])},
        )


#: the inner loop of each value of ``NMPCOptions.inner``
INNER_LOOP_CLASSES = {"none": SampleHold, "plan": PlanLoop, "tension": TensionLoop}

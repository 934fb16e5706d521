"""The planner interface: a sample in (docs/design.md "The sample"), a trajectory out.

Every planner -- learned or rule-based -- returns ``Trajectory`` poses (T, 3) = x, y, yaw in
the ego frame of the sample, at the planner's own step ``dt`` (0.5 s for every planner here,
the sample's future step); the same metric code scores them all. ``plan_batch`` takes
stacked samples (leading batch axis) and returns (B, T, 3); the default loops over
``plan``, learned planners run one forward pass. In closed loop, ``plan(sample, context)``
also gets a frozen :class:`PlanContext` per call (map, route, pose, time), with the live
experts in it only for a planner whose class is ``privileged`` (the expert).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from sim.routes import RoadRoute

if TYPE_CHECKING:  # types only: planners/ reads the simulator's objects, never builds them
    from sim.experts import Experts
    from sim.roads import LaneGraph
    from sim.world import VehicleStates


class PlanningFailure(ValueError):
    """A planner's declared failure to plan at one instant (a non-finite or too short plan,
    no feasible proposal). The closed loop records it as a planner failure and the ego
    brakes until a later plan succeeds; any other exception is a bug and stops the run."""


@dataclass(frozen=True)
class Trajectory:
    """Planned ego poses in the sample's ego frame."""

    poses: np.ndarray
    """(T, 3): x [m], y [m], yaw [rad] at t = dt, 2 dt, ..., T dt."""
    dt: float
    """Step [s]: always the producer's own (a planner's ``dt``), never assumed."""

    def __post_init__(self) -> None:
        p = np.asarray(self.poses, dtype=float)
        if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 1:
            raise ValueError(f"Trajectory.poses must be (T, 3), got {p.shape}")
        if not np.isfinite(p).all():
            raise PlanningFailure("Trajectory.poses has non-finite values")
        if not self.dt > 0:
            raise ValueError(f"Trajectory.dt must be > 0, got {self.dt}")
        object.__setattr__(self, "poses", p)


@dataclass(frozen=True)
class ExpertSnapshot:
    """What the privileged planner sees at a planning instant: the live expert drivers and
    the true vehicle states. Read only: :meth:`sim.experts.Experts.predict` rolls a copy."""

    experts: Experts
    states: VehicleStates


@dataclass(frozen=True)
class PlanContext:
    """What a closed-loop episode tells its planner besides the sample, new at every
    planning call (frozen: nothing a planner or the runner does changes one it was given).
    Rule-based planners read the map, the route and the ego's pose here; ``privileged`` is
    filled only for planners whose class sets ``privileged = True`` (the expert)."""

    graph: LaneGraph
    route: tuple[int, ...] | RoadRoute
    """The ego's route at this instant: its roadblocks (a sim.routes.RoadRoute; the planner
    picks the lane), or lane ids, consecutive successors (closed_loop.route)."""
    pose: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """The ego's world pose (x [m], y [m], yaw [rad]) at the sample time (read-only)."""
    time: float = 0.0
    """Episode time of the sample [s]."""
    privileged: ExpertSnapshot | None = None

    def __post_init__(self) -> None:
        pose = np.array(self.pose, dtype=float)
        if pose.shape != (3,):
            raise ValueError(f"PlanContext.pose must be (x, y, yaw), got shape {pose.shape}")
        pose.flags.writeable = False
        object.__setattr__(self, "pose", pose)
        if not isinstance(self.route, RoadRoute):
            object.__setattr__(self, "route", tuple(int(r) for r in self.route))


class Planner:
    """Base class: subclasses implement :meth:`plan` (or :meth:`plan_batch`).

    A planner with ``needs_context = True`` (the rule-based ones) can only run in closed
    loop, which passes a :class:`PlanContext` with every :meth:`plan` call; one with
    ``privileged = True`` also gets the live experts in it.
    """

    name = "planner"
    dt: float
    """The step of the poses this planner returns [s] (set by each planner)."""
    seed: int | None = None
    """Training seed of a learned planner (None for rule-based ones)."""
    needs_context = False
    privileged = False

    def __init_subclass__(cls, **kw) -> None:
        # plan and plan_batch default to each other: a planner must override one of them,
        # or it would recurse forever on its first call. Caught when the class is defined.
        super().__init_subclass__(**kw)
        if cls.plan is Planner.plan and cls.plan_batch is Planner.plan_batch:
            raise TypeError(f"planner {cls.__name__} must implement plan or plan_batch")

    def reset(self) -> None:
        """Start an episode (closed loop); forget anything kept from the last one."""

    def plan_with_outputs(self, samples: dict[str, np.ndarray]
                          ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """:meth:`plan_batch` and whatever else the planner predicts (a learned planner's
        model outputs, e.g. the other agents' motion); rule-based planners add nothing."""
        return self.plan_batch(samples), {}

    def plan(self, sample: dict[str, np.ndarray], context: PlanContext | None = None
             ) -> Trajectory:
        """One sample's plan; ``context`` is the closed loop's at this call (None in open
        loop, where a planner that needs one raises)."""
        out = self.plan_batch({k: np.asarray(v)[None] for k, v in sample.items()})
        return Trajectory(out[0], self.dt)

    def plan_batch(self, samples: dict[str, np.ndarray]) -> np.ndarray:
        """Stacked samples (leading batch axis) -> plans (B, T, 3), without a context."""
        n = len(samples["agent_hist"])
        return np.stack([self.plan({k: v[i] for k, v in samples.items()}).poses
                         for i in range(n)])


def unprivileged(planner: Planner, context: PlanContext | None) -> PlanContext | None:
    """``context`` as ``planner`` may see it: without the expert snapshot unless the
    planner's class is privileged."""
    if context is None or planner.privileged or context.privileged is None:
        return context
    return dataclasses.replace(context, privileged=None)


def require_context(planner: Planner, context: PlanContext | None) -> PlanContext:
    """``context``, or a ValueError naming the planner (it runs in closed loop only)."""
    if context is None:
        raise ValueError(f"{planner.name} needs a PlanContext (closed loop only)")
    return context


class ConstantVelocity(Planner):
    """The ego keeps its current velocity vector (in its own frame) and heading."""

    name = "constant_velocity"

    def __init__(self, future: int = 6, dt: float = 0.5):
        self.future, self.dt = future, dt

    def plan_batch(self, samples: dict[str, np.ndarray]) -> np.ndarray:
        cur = np.asarray(samples["agent_hist"])[:, 0, -1]  # (B, 7)
        t = np.arange(1, self.future + 1) * self.dt
        xy = cur[:, None, :2] + cur[:, None, 4:6] * t[None, :, None]
        yaw = np.broadcast_to(np.arctan2(cur[:, 3], cur[:, 2])[:, None], xy.shape[:2])
        return np.concatenate((xy, yaw[..., None]), -1)

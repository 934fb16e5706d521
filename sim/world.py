"""One MuJoCo model holding a map's ground and markings and N vehicles: the headless world.

The model is built once per layout (map + list of vehicle classes) with MuJoCo's native
``MjSpec`` (PyMJCF would take ~15 ms per vehicle) and reused across episodes by resetting
state. Vehicles are driven through :class:`sim.vehicle.LowLevelController`; actuator values
are held between control updates and physics runs ``mj_step(nstep=k)`` in one call, so no
Python code runs per physics step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import mujoco
import numpy as np

from sim.geometry import box_corners, boxes_overlap, polyline_arclength
from sim.roads import LaneGraph, MapType
from sim.vehicle import (
    GROUND_BITS,
    VEHICLE_CLASSES,
    WHEEL_NAMES,
    LowLevelController,
    VehicleParams,
    add_vehicle,
    bicycle_angle,
)


@dataclass(frozen=True)
class WorldConfig:
    """Simulation settings."""

    dt_phys: float = 0.005
    """Physics step [s]: chosen by measurement, see README's simulator notes."""
    dt_ctrl: float = 0.05
    """Control period [s] (20 Hz); a multiple of dt_phys."""
    markings: bool = True
    """Add road markings as visual-only geoms."""
    ground_friction: float = 0.1
    """Friction of the ground plane; MuJoCo takes the larger of the two geoms' values, so the
    tyres' own friction (VehicleParams.tyre_friction) decides tyre-road contact."""

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and (not math.isfinite(v) or v <= 0):
                raise ValueError(f"WorldConfig.{f.name} must be a positive number, got {v}")
        ratio = self.dt_ctrl / self.dt_phys
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(f"WorldConfig.dt_ctrl ({self.dt_ctrl}) must be a whole multiple "
                             f"of dt_phys ({self.dt_phys})")

    @property
    def substeps(self) -> int:
        return int(round(self.dt_ctrl / self.dt_phys))


@dataclass(frozen=True)
class Spawn:
    """Where a vehicle starts: on ``lane`` at arclength ``s`` [m], lateral offset ``d`` [m]."""

    lane: int
    s: float
    speed: float = 0.0
    d: float = 0.0


@dataclass(frozen=True)
class VehicleStates:
    """States of all N vehicles at one instant (world frame unless said otherwise).

    xy (N, 2) footprint centre [m]; yaw (N,) [rad]; z (N,) body origin height [m];
    up (N,) z component of the body's up axis (1 upright, < 0 flipped);
    vel (N, 2) world velocity [m/s]; vel_body (N, 2) forward / left velocity [m/s];
    accel_body (N, 2) forward / left acceleration: world velocity change over the last control
    period, in the current body frame [m/s^2];
    yaw_rate (N,) [rad/s]; steer (N,) bicycle-equivalent front-wheel angle [rad];
    wheel_omega (N, 4) spin rates fl, fr, rl, rr [rad/s].
    """

    time: float
    xy: np.ndarray
    yaw: np.ndarray
    z: np.ndarray
    up: np.ndarray
    vel: np.ndarray
    vel_body: np.ndarray
    accel_body: np.ndarray
    yaw_rate: np.ndarray
    steer: np.ndarray
    wheel_omega: np.ndarray

    @property
    def speed(self) -> np.ndarray:
        """(N,) signed forward speed [m/s]."""
        return self.vel_body[:, 0]

    def as_array(self) -> np.ndarray:
        """(N, 17) float64 row per vehicle: the byte-exact log format."""
        return np.concatenate([self.xy, self.yaw[:, None], self.z[:, None], self.up[:, None],
                               self.vel, self.vel_body, self.accel_body,
                               self.yaw_rate[:, None], self.steer[:, None], self.wheel_omega],
                              axis=1)


def _add_markings(spec: mujoco.MjSpec, graph: LaneGraph) -> int:
    """Road markings as thin visual-only boxes (contype = conaffinity = 0). Returns the count."""
    count = 0
    colors = {MapType.DASHED: [1, 1, 1, 1], MapType.SOLID: [0.95, 0.8, 0.2, 1],
              MapType.EDGE: [1, 1, 1, 1]}
    for pts, kind in graph.polylines():
        if kind not in colors:
            continue
        s = polyline_arclength(pts)
        if kind == MapType.DASHED:  # 3 m dashes every 9 m
            starts = np.arange(0.0, s[-1] - 3.0, 9.0)
            pieces = [(a, a + 3.0) for a in starts]
        else:  # solid lines in pieces short enough to follow the curvature
            n = max(int(math.ceil(s[-1] / 4.0)), 1)
            edges = np.linspace(0.0, s[-1], n + 1)
            pieces = list(zip(edges[:-1], edges[1:], strict=False))
        for a, b in pieces:
            p0 = np.array([np.interp(a, s, pts[:, 0]), np.interp(a, s, pts[:, 1])])
            p1 = np.array([np.interp(b, s, pts[:, 0]), np.interp(b, s, pts[:, 1])])
            mid, delta = (p0 + p1) / 2, p1 - p0
            yaw = math.atan2(delta[1], delta[0])
            spec.worldbody.add_geom(
                type=mujoco.mjtGeom.mjGEOM_BOX, size=[np.linalg.norm(delta) / 2, 0.075, 0.001],
                pos=[mid[0], mid[1], 0.001], quat=[math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)],
                rgba=colors[kind], contype=0, conaffinity=0, group=1)
            count += 1
    return count


def build_spec(graph: LaneGraph | None, params: list[VehicleParams], config: WorldConfig,
               colors: list[tuple] | None = None) -> mujoco.MjSpec:
    """The MjSpec of a layout: ground plane, markings (if a graph is given), vehicles v0..vN-1."""
    spec = mujoco.MjSpec()
    spec.modelname = "fump_world"
    spec.compiler.degree = False  # every angle in this project is in radians
    opt = spec.option
    opt.timestep = config.dt_phys
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    opt.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    spec.worldbody.add_geom(name="ground", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 1],
                            rgba=[0.35, 0.35, 0.37, 1], contype=GROUND_BITS,
                            conaffinity=GROUND_BITS, condim=3,
                            friction=[config.ground_friction, 0.0, 0.0])
    if graph is not None and config.markings:
        _add_markings(spec, graph)
    palette = colors or [(0.2, 0.4, 0.8, 1.0)] * len(params)
    for i, p in enumerate(params):
        add_vehicle(spec, f"v{i}", p, rgba=palette[i])
    return spec


class World:
    """A map with N vehicles in one MuJoCo model.

    Build once per layout; call :meth:`reset` with spawns for each episode, then :meth:`step`
    with one ``(steer, accel)`` command per vehicle per control period.
    """

    def __init__(self, graph: LaneGraph, classes: list[str],
                 config: WorldConfig = WorldConfig(), params: list[VehicleParams] | None = None,
                 controller_params: list[VehicleParams] | None = None):
        """``params``: the vehicles as built (default: their class's); ``controller_params``:
        what the low-level controllers believe them to be (default: ``params``), so that a
        perturbed vehicle (heavier, less grip) is driven by a controller tuned for the
        nominal one."""
        if len(classes) == 0:
            raise ValueError("World needs at least one vehicle")
        unknown = [c for c in classes if c not in VEHICLE_CLASSES]
        if unknown:
            raise ValueError(f"unknown vehicle classes {unknown}; known: {list(VEHICLE_CLASSES)}")
        if params is not None and len(params) != len(classes):
            raise ValueError(f"World: {len(params)} params for {len(classes)} vehicles")
        self.graph, self.config, self.classes = graph, config, list(classes)
        self.params = list(params) if params is not None else [VEHICLE_CLASSES[c]
                                                                for c in classes]
        self.spec = build_spec(graph, self.params, config)
        self.model = self.spec.compile()
        self.data = mujoco.MjData(self.model)
        self.n = len(classes)
        self.size = np.array([[p.length, p.width] for p in self.params])
        if controller_params is not None and len(controller_params) != len(classes):
            raise ValueError(f"World: {len(controller_params)} controller_params for "
                             f"{len(classes)} vehicles")
        self.controller = LowLevelController(
            self.params if controller_params is None else list(controller_params),
            config.dt_ctrl)
        m = self.model
        jid = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)  # noqa: E731
        aid = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, name)  # noqa: E731
        v = [f"v{i}" for i in range(self.n)]
        free = np.array([jid(f"{x}_free") for x in v])
        self._qpos = m.jnt_qposadr[free]
        self._qvel = m.jnt_dofadr[free]
        self._steer_q = np.array([[m.jnt_qposadr[jid(f"{x}_steer_{w}")] for w in ("fl", "fr")]
                                  for x in v])
        self._spin_q = np.array([[m.jnt_qposadr[jid(f"{x}_spin_{w}")] for w in WHEEL_NAMES]
                                 for x in v])
        self._spin_v = np.array([[m.jnt_dofadr[jid(f"{x}_spin_{w}")] for w in WHEEL_NAMES]
                                 for x in v])
        self._steer_a = np.array([[aid(f"{x}_steer_{w}") for w in ("fl", "fr")] for x in v])
        self._steer_act = m.actuator_actadr[self._steer_a]
        self._drive_a = np.array([[aid(f"{x}_drive_{w}") for w in ("rl", "rr")] for x in v])
        self._brake_a = np.array([[aid(f"{x}_brake_{w}") for w in WHEEL_NAMES] for x in v])
        self._body = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, x) for x in v])
        geom_vehicle = np.full(m.ngeom, -1)
        for i, x in enumerate(v):
            geom_vehicle[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{x}_chassis")] = i
        self._geom_vehicle = geom_vehicle
        self._radius = np.array([p.wheel_radius for p in self.params])
        # Flat index arrays, built once: the per-control-step reads are single gathers.
        self._i_pos = self._qpos[:, None] + np.arange(3)[None]
        self._i_quat = self._qpos[:, None] + np.arange(3, 7)[None]
        self._i_vel = self._qvel[:, None] + np.arange(2)[None]
        self._i_omega = self._qvel[:, None] + np.arange(3, 6)[None]
        self._acc_world = np.zeros((self.n, 2))

    @property
    def time(self) -> float:
        return float(self.data.time)

    # --- episodes -------------------------------------------------------------------------
    def poses_of(self, spawns: list[Spawn]) -> tuple[np.ndarray, np.ndarray]:
        """World (N, 2) positions and (N,) yaws of spawns; validates them."""
        if len(spawns) != self.n:
            raise ValueError(f"World has {self.n} vehicles, got {len(spawns)} spawns")
        xy, yaw = np.zeros((self.n, 2)), np.zeros(self.n)
        for i, sp in enumerate(spawns):
            if not 0 <= sp.lane < len(self.graph.lanes):
                raise ValueError(f"spawn {i}: lane {sp.lane} not in the map "
                                 f"({len(self.graph.lanes)} lanes)")
            lane = self.graph.lanes[sp.lane]
            if not 0.0 <= sp.s <= lane.length:
                raise ValueError(f"spawn {i}: s={sp.s} outside lane {sp.lane} "
                                 f"[0, {lane.length:.2f}]")
            if not (math.isfinite(sp.speed) and 0.0 <= sp.speed <= 60.0):
                raise ValueError(f"spawn {i}: speed must be in [0, 60] m/s, got {sp.speed}")
            if abs(sp.d) > lane.width / 2:
                raise ValueError(f"spawn {i}: |d|={abs(sp.d)} beyond the lane's half width")
            xy[i] = lane.to_xy(np.array(sp.s), np.array(sp.d))
            yaw[i] = lane.heading_at(np.array(sp.s))
        corners = box_corners(xy, yaw, self.size[:, 0] + 1.0, self.size[:, 1] + 0.2)
        overlap = boxes_overlap(corners[:, None], corners[None, :])
        np.fill_diagonal(overlap, False)
        if np.any(overlap):
            i, j = np.argwhere(overlap)[0]
            raise ValueError(f"spawns {i} and {j} overlap (vehicles need 0.5 m of clearance)")
        return xy, yaw

    def reset(self, spawns: list[Spawn]) -> VehicleStates:
        """Put every vehicle at its spawn, moving straight at its speed; time = 0."""
        xy, yaw = self.poses_of(spawns)  # validates before anything is touched
        return self.reset_to(xy, yaw, np.array([sp.speed for sp in spawns], dtype=float))

    def reset_to(self, xy: np.ndarray, yaw: np.ndarray, speed: np.ndarray) -> VehicleStates:
        """Put the vehicles at world poses (N, 2), (N,) moving straight at speeds (N,)."""
        xy, yaw, speed = (np.asarray(a, dtype=float) for a in (xy, yaw, speed))
        if xy.shape != (self.n, 2) or yaw.shape != (self.n,) or speed.shape != (self.n,):
            raise ValueError(f"reset_to needs xy ({self.n}, 2), yaw and speed ({self.n},)")
        if not (np.all(np.isfinite(xy)) and np.all(np.isfinite(yaw))
                and np.all(np.isfinite(speed))):
            raise ValueError("reset_to: poses and speeds must be finite")
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        q = self._qpos[:, None] + np.arange(7)[None]
        qpos = np.zeros((self.n, 7))
        qpos[:, :2] = xy
        qpos[:, 2] = self._radius
        qpos[:, 3], qpos[:, 6] = np.cos(yaw / 2), np.sin(yaw / 2)
        d.qpos[q] = qpos
        qv = self._qvel[:, None] + np.arange(6)[None]
        qvel = np.zeros((self.n, 6))
        qvel[:, 0], qvel[:, 1] = speed * np.cos(yaw), speed * np.sin(yaw)
        d.qvel[qv] = qvel
        d.qvel[self._spin_v] = (speed / self._radius)[:, None]
        mujoco.mj_forward(m, d)
        self.controller.reset(speed)
        self._acc_world = np.zeros((self.n, 2))
        return self.state()

    def place(self, idx: np.ndarray, xy: np.ndarray, yaw: np.ndarray, vel: np.ndarray,
              yaw_rate: np.ndarray) -> None:
        """Move vehicles ``idx`` to world poses (k, 2), (k,) with world velocities (k, 2) and
        yaw rates (k,), upright and with rolling wheels: how a log-replay (non-reactive)
        closed loop replays the other vehicles. Their heights are kept."""
        idx = np.asarray(idx, dtype=int)
        if len(idx) == 0:
            return
        d = self.data
        q = self._qpos[idx]
        d.qpos[q] = xy[:, 0]
        d.qpos[q + 1] = xy[:, 1]
        d.qpos[self._i_quat[idx]] = np.stack([np.cos(yaw / 2), np.zeros_like(yaw),
                                              np.zeros_like(yaw), np.sin(yaw / 2)], 1)
        v = self._qvel[idx]
        d.qvel[v], d.qvel[v + 1], d.qvel[v + 2] = vel[:, 0], vel[:, 1], 0.0
        d.qvel[v + 3], d.qvel[v + 4], d.qvel[v + 5] = 0.0, 0.0, yaw_rate
        speed = np.cos(yaw) * vel[:, 0] + np.sin(yaw) * vel[:, 1]
        d.qvel[self._spin_v[idx]] = (speed / self._radius[idx])[:, None]

    # --- stepping -------------------------------------------------------------------------
    def step(self, commands: np.ndarray) -> None:
        """Advance one control period with ``commands`` (N, 2): steer [rad], accel [m/s^2]."""
        d = self.data
        vel_w = d.qvel[self._i_vel]
        yaw = self._yaw()
        speed = np.cos(yaw) * vel_w[:, 0] + np.sin(yaw) * vel_w[:, 1]
        steer_rate, drive, brake = self.controller.compute(
            commands, speed, d.act[self._steer_act], d.qvel[self._spin_v])
        d.ctrl[self._steer_a] = steer_rate
        d.ctrl[self._drive_a] = drive
        d.ctrl[self._brake_a] = brake
        mujoco.mj_step(self.model, d, nstep=self.config.substeps)
        self._acc_world = (d.qvel[self._i_vel] - vel_w) / self.config.dt_ctrl

    def _yaw(self) -> np.ndarray:
        w, x, y, z = self.data.qpos[self._i_quat].T
        return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))

    def state(self) -> VehicleStates:
        """Every vehicle's state in one vectorised read."""
        d = self.data
        pos = d.qpos[self._i_pos]
        yaw = self._yaw()
        vel = d.qvel[self._i_vel]
        c, s = np.cos(yaw), np.sin(yaw)
        vel_body = np.stack([c * vel[:, 0] + s * vel[:, 1], -s * vel[:, 0] + c * vel[:, 1]], 1)
        acc = self._acc_world
        accel_body = np.stack([c * acc[:, 0] + s * acc[:, 1], -s * acc[:, 0] + c * acc[:, 1]], 1)
        xmat = d.xmat[self._body].reshape(self.n, 3, 3)
        omega_local = d.qvel[self._i_omega]
        yaw_rate = np.einsum("nj,nj->n", xmat[:, 2, :], omega_local)  # world z of omega
        return VehicleStates(
            time=self.time, xy=pos[:, :2].copy(), yaw=yaw, z=pos[:, 2].copy(),
            up=xmat[:, 2, 2].copy(), vel=vel.copy(), vel_body=vel_body,
            accel_body=accel_body, yaw_rate=yaw_rate,
            steer=bicycle_angle(d.qpos[self._steer_q]), wheel_omega=d.qvel[self._spin_v].copy())

    # --- events ---------------------------------------------------------------------------
    def vehicle_contacts(self) -> np.ndarray:
        """(K, 2) sorted index pairs of vehicles whose bodies touch at the current step."""
        ncon = self.data.ncon
        if ncon == 0:
            return np.zeros((0, 2), dtype=int)
        g = self.data.contact.geom[:ncon]
        v = self._geom_vehicle[g]
        both = (v[:, 0] >= 0) & (v[:, 1] >= 0) & (v[:, 0] != v[:, 1])
        pairs = np.sort(v[both], axis=1)
        return np.unique(pairs, axis=0) if len(pairs) else np.zeros((0, 2), dtype=int)

    def corners(self, states: VehicleStates | None = None) -> np.ndarray:
        """(N, 4, 2) footprint corners."""
        st = states or self.state()
        return box_corners(st.xy, st.yaw, self.size[:, 0], self.size[:, 1])

    def offroad(self, states: VehicleStates | None = None) -> np.ndarray:
        """(N,) bool: some corner of the vehicle is off the drivable area."""
        return ~np.all(self.graph.is_drivable(self.corners(states)), axis=1)


def sample_spawns(graph: LaneGraph, classes: list[str], rng: np.random.Generator,
                  speed_fraction: tuple[float, float] = (0.5, 0.9), gap: float = 8.0,
                  kinds: tuple[str, ...] = ("road", "ring", "ramp"),
                  lanes: list[int] | None = None, dead_end_margin: float = 50.0) -> list[Spawn]:
    """Random non-overlapping spawns on the graph's lanes, ``gap`` metres between bumpers.

    On a lane with no successor, vehicles start at least ``dead_end_margin`` metres before
    its end, so that they can stop in time.

    Raises ValueError when the lanes cannot hold the vehicles.
    """
    ids = lanes if lanes is not None else [ln.id for ln in graph.lanes if ln.kind in kinds]
    lengths = np.array([graph.lanes[i].length for i in ids])
    need = sum(VEHICLE_CLASSES[c].length + gap for c in classes)
    if need > lengths.sum():
        raise ValueError(f"{len(classes)} vehicles need {need:.0f} m of lane with a {gap} m gap, "
                         f"the lanes offer {lengths.sum():.0f} m")
    spawns: list[Spawn] = []
    placed: list[tuple[np.ndarray, float, float, float]] = []  # xy, yaw, half length, half width
    for i, cls in enumerate(classes):
        p = VEHICLE_CLASSES[cls]
        half, half_w = p.length / 2 + gap / 2, p.width / 2 + 0.3
        for _ in range(200):
            lane = int(rng.choice(ids, p=lengths / lengths.sum()))
            ln = graph.lanes[lane]
            if ln.length < 2 * half:
                continue
            hi = ln.length - half - (0.0 if ln.successors else dead_end_margin)
            if hi <= half:
                continue
            s = float(rng.uniform(half, hi))
            xy = ln.to_xy(np.array(s))
            yaw = float(ln.heading_at(np.array(s)))
            # Free when, in every placed vehicle's frame, the two footprints (with the gap)
            # are apart along or across it.
            if all(abs(rel[0]) >= half + ph or abs(rel[1]) >= half_w + pw
                   for pxy, pyaw, ph, pw in placed
                   for rel in [_in_frame(xy, pxy, pyaw)]):
                break
        else:
            raise ValueError(f"could not place vehicle {i} ({cls}) after 200 tries: "
                             f"{len(classes)} vehicles are more than these lanes hold")
        placed.append((xy, yaw, half, half_w))
        frac = rng.uniform(*speed_fraction)
        spawns.append(Spawn(lane=lane, s=s, speed=float(frac * graph.lanes[lane].speed_limit)))
    return spawns


def _in_frame(xy: np.ndarray, origin: np.ndarray, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    d = xy - origin
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])

"""Scenarios: which world, which route, which sensor, which changes. Parsed from ``sim:`` URI options.

- ``sim:town``: one drive of ``length_m`` (default 1200 m) through a town, with revisits, some of them the
  other way round.
- ``sim:campus?sessions=N&session=k``: N drives over overlapping routes of one campus; between sessions the
  season (leaf density), the parked cars and the people and traffic change. GPS-like positions. Revisits
  under chosen conditions (the world stays the one of the N sessions):

  - ``route=j`` drives session j's route (default: k's own) in session k's season, parked cars and traffic;
  - ``reverse=1`` drives the route from its end back to its start, in the lane of that direction;
  - ``lane_m=X`` drives X metres left of the lane's centre (3.5: the next lane over; negative: to the right),
    as long as the car stays on the two driving lanes, 1 m clear of the parked cars (-0.75 <= X <= 4.25);
  - ``drive=d`` (default 0) is another drive of the same route and session: the driver's speeds, lane wander
    and body motion, the traffic and people, the sensor noise and the GPS errors are drawn anew.
- ``sim:trajectory?poses=FILE``: streets generated along a recorded KITTI or TUM trajectory; ``format``
  (auto|kitti|tum) says which, ``frame`` (auto|cam|zup) whether its poses are KITTI's camera frame (auto: a
  KITTI file is, a TUM file is z-up); ``mount`` (kitti|none|FILE: a KITTI ``calib.txt``) where the LiDAR sits
  on the camera whose poses a camera-frame file holds (`odometry.sim.trajectory`); ``start=K`` skips its
  first K poses.

Options common to all: ``seed`` (int), ``sensor`` (vlp16|hdl32|hdl64|os1_128), ``columns``, ``frames``
(truncate), ``length_m``, ``deskewed`` (0|1), ``noise`` (range sigma, metres), ``calib`` (0|1: per-beam
calibration errors), ``agents`` (0|1: pedestrians and moving cars).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from functools import partial

import numpy as np

from odometry.base.errors import ConfigError
from odometry.base.sensors import get_sensor
from odometry.sim.agents import AgentBoxes, town_agents
from odometry.sim.layout import CAMPUS, TOWN, TownLayout, TownStyle
from odometry.sim.routes import Route, drive_through
from odometry.sim.sensors import RECORDED_UNITS, SimSensor, make_sim_sensor
from odometry.sim.town import build_town
from odometry.sim.world import World, WorldVariant

SCENARIOS = ("town", "campus", "trajectory")

#: Blocks within this distance of the route are built (beyond it the sensor sees little through the
#: first row of buildings).
BUILD_RADIUS_M = 90.0

#: Leaf density by session for the campus: summer, autumn, winter, spring.
SEASON_FOLIAGE = (1.0, 0.55, 0.12, 0.75)

_COMMON = {"seed", "sensor", "columns", "frames", "length_m", "deskewed", "noise", "calib", "agents"}
_ALLOWED = {
    "town": _COMMON,
    "campus": _COMMON | {"sessions", "session", "route", "reverse", "lane_m", "drive"},
    "trajectory": _COMMON | {"poses", "format", "frame", "mount", "start"},
}
#: Every option of some scenario (`parse_options` then checks those of the scenario named).
OPTIONS = frozenset().union(*_ALLOWED.values())


@dataclass(frozen=True)
class SimOptions:
    """Everything a ``sim:`` URI can set (defaults documented in the module docstring)."""

    scenario: str
    seed: int = 1
    sensor: str = "hdl64"
    columns: int | None = None
    frames: int | None = None
    length_m: float | None = None
    deskewed: bool = False
    noise: float | None = None
    calib: bool = True
    agents: bool = True
    sessions: int = 4
    session: int = 0
    route: int | None = None
    reverse: bool = False
    lane_m: float = 0.0
    drive: int = 0
    poses: str | None = None
    format: str = "auto"
    frame: str = "auto"
    mount: str = "kitti"
    start: int = 0


def _as_int(key: str, text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise ConfigError(f"option {key}={text!r} must be an integer") from None


def _as_float(key: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ConfigError(f"option {key}={text!r} must be a number") from None
    if not np.isfinite(value):
        raise ConfigError(f"option {key}={text!r} must be finite")
    return value


def _as_bool(key: str, text: str) -> bool:
    if text.lower() in {"1", "true", "yes", "on"}:
        return True
    if text.lower() in {"0", "false", "no", "off"}:
        return False
    raise ConfigError(f"option {key}={text!r} must be 0 or 1")


def parse_options(scenario: str, options: dict[str, str]) -> SimOptions:
    """Validate the scenario name and its options; raises `ConfigError` naming the bad one."""
    name = scenario.strip().strip("/").lower() or "town"
    if name not in SCENARIOS:
        raise ConfigError(f"unknown simulator scenario {scenario!r}; known scenarios: {', '.join(SCENARIOS)}")
    unknown = sorted(set(options) - _ALLOWED[name])
    if unknown:
        raise ConfigError(f"sim:{name} does not take option(s) {', '.join(unknown)}; it takes {sorted(_ALLOWED[name])}")
    get = options.get
    values: dict = {"scenario": name}
    for key in ("seed", "columns", "frames", "sessions", "session", "route", "drive", "start"):
        if get(key) is not None:
            values[key] = _as_int(key, get(key))
    for key in ("length_m", "noise", "lane_m"):
        if get(key) is not None:
            values[key] = _as_float(key, get(key))
    for key in ("deskewed", "calib", "agents", "reverse"):
        if get(key) is not None:
            values[key] = _as_bool(key, get(key))
    for key in ("sensor", "poses", "format", "frame", "mount"):
        if get(key) is not None:
            values[key] = get(key)
    opts = SimOptions(**values)
    if opts.frames is not None and opts.frames < 1:
        raise ConfigError(f"frames must be >= 1, got {opts.frames}")
    if opts.length_m is not None and opts.length_m <= 0:
        raise ConfigError(f"length_m must be positive, got {opts.length_m}")
    if opts.sessions < 1 or not 0 <= opts.session < opts.sessions:
        raise ConfigError(f"session must lie in [0, sessions={opts.sessions}), got {opts.session}")
    if opts.route is not None and not 0 <= opts.route < opts.sessions:
        raise ConfigError(f"route must lie in [0, sessions={opts.sessions}), got {opts.route}")
    if opts.drive < 0:
        raise ConfigError(f"drive must be >= 0, got {opts.drive}")
    if name == "trajectory" and not opts.poses:
        raise ConfigError("sim:trajectory needs poses=FILE (a KITTI or TUM trajectory)")
    return opts


def build_sensor(opts: SimOptions) -> SimSensor:
    """The scenario's sensor; ``sim:trajectory`` replays a recording, so its unit is that recording's: the
    returns it kept and the calibration errors measured on its scans (`RECORDED_UNITS`)."""
    recorded = RECORDED_UNITS.get(get_sensor(opts.sensor).name) if opts.scenario == "trajectory" else None
    unit = {} if recorded is None else asdict(recorded)
    if not opts.calib:
        unit = {**unit, "elevation_error_deg": 0.0, "range_offset_m": 0.0, "elevation_bias_deg": 0.0}
    return make_sim_sensor(
        opts.sensor, columns=opts.columns, calibration_seed=opts.seed, range_noise_m=opts.noise, **unit
    )


@dataclass
class Plan:
    """A scenario made concrete: one session's route, world recipe and agents.

    ``world_key`` identifies the static mesh (the per-process scene cache is keyed by it);
    ``build_world()`` makes it; ``world_version`` changes when the recipe builds something else.
    """

    name: str
    route: Route
    world_key: tuple
    build_world: Callable[[], World]
    agents: AgentBoxes
    seed: int
    session: int = 0
    gps_noise_m: float = 0.0
    drive: int = 0
    #: Version of this kind of world, added to the renderer's (`SimSequence.render_version`) where it is set:
    #: a world recipe that changes what it builds invalidates the scan caches of its own URIs only.
    world_version: str = ""

    def rng(self, *purpose: int) -> np.random.Generator:
        """Random numbers for one ``purpose`` of this drive (drive 0 keeps the streams of the plain sessions)."""
        return np.random.default_rng([self.seed, self.session, *purpose, *([self.drive] if self.drive else [])])


def town_plan(name, route, layout: TownLayout, blocks, variant: WorldVariant, agents, seed, **kw) -> Plan:
    key = ("town", layout.seed, layout.style, tuple(blocks), variant)
    return Plan(name, route, key, partial(build_town, layout, blocks, variant), agents, seed, **kw)


def _agents(opts: SimOptions, layout: TownLayout, blocks, session: int, per_block: float, vehicles: int) -> AgentBoxes:
    rng = np.random.default_rng([opts.seed, session, 31, *([opts.drive] if opts.drive else [])])
    count = int(round(per_block * len(blocks))) if opts.agents else 0
    return town_agents(layout, blocks, rng, count, vehicles if opts.agents else 0)


def plan_town(opts: SimOptions, style: TownStyle = TOWN) -> Plan:
    layout = TownLayout.from_seed(opts.seed, style)
    length = 1200.0 if opts.length_m is None else opts.length_m
    route = drive_through(layout, length, np.random.default_rng([opts.seed, 11]))
    blocks = layout.blocks_near(route.xy_samples(), BUILD_RADIUS_M)
    agents = _agents(opts, layout, blocks, 0, per_block=1.5, vehicles=max(2, len(blocks) // 3))
    return town_plan(f"sim-town-{opts.seed}", route, layout, blocks, WorldVariant(), agents, opts.seed)


def plan_campus(opts: SimOptions) -> Plan:
    """Session ``opts.session`` of the campus. The world is built from the union of all sessions' routes,
    so every session sees the same buildings and streets."""
    layout = TownLayout.from_seed(opts.seed, CAMPUS)
    length = 800.0 if opts.length_m is None else opts.length_m
    routes = [drive_through(layout, length, np.random.default_rng([opts.seed, 13, k])) for k in range(opts.sessions)]
    union = np.concatenate([r.xy_samples() for r in routes])
    blocks = layout.blocks_near(union, BUILD_RADIUS_M)
    k = opts.session
    variant = WorldVariant(foliage=SEASON_FOLIAGE[k % len(SEASON_FOLIAGE)], parking_seed=k)
    agents = _agents(opts, layout, blocks, k, per_block=3.0, vehicles=max(2, len(blocks) // 2))
    route, label = _campus_drive(opts, layout, length)
    name = f"sim-campus-{opts.seed}-s{k}of{opts.sessions}{label}"
    return town_plan(
        name, route, layout, blocks, variant, agents, opts.seed, session=k, gps_noise_m=1.5, drive=opts.drive
    )


def _campus_drive(opts: SimOptions, layout: TownLayout, length: float) -> tuple[Route, str]:
    """Session ``opts.session``'s drive of route ``opts.route`` (reversed, shifted, another driver) and a name
    suffix saying so (empty for a plain session)."""
    j = opts.session if opts.route is None else opts.route
    lane = layout.style.lane_offset_m  # the driving line, right of the centre line
    reach = 2.0 * lane - 1.0  # the two driving lanes, 1 m clear of the parked cars
    if abs(lane - opts.lane_m) > reach:
        raise ConfigError(
            f"lane_m={opts.lane_m:g} leaves the driving lanes: keep it within [{lane - reach:g}, {lane + reach:g}]"
        )
    driver = np.random.default_rng([opts.seed, 13, j, opts.drive]) if opts.drive else None
    route = drive_through(
        layout,
        length,
        np.random.default_rng([opts.seed, 13, j]),
        reverse=opts.reverse,
        lane_shift_m=opts.lane_m,
        driver=driver,
    )
    label = "" if j == opts.session else f"-route{j}"
    label += ("-reverse" if opts.reverse else "") + (f"-lane{opts.lane_m:+g}m" if opts.lane_m else "")
    return route, label + (f"-drive{opts.drive}" if opts.drive else "")


def gps_positions(positions: np.ndarray, stamps: np.ndarray, sigma_m: float, rng: np.random.Generator) -> np.ndarray:
    """GPS-like fixes: a slowly wandering bias (about ``sigma_m``, 30 s correlation) plus 0.3 m jitter."""
    dt = np.diff(stamps, prepend=stamps[0])
    keep = np.exp(-dt / 30.0)
    bias = np.zeros((len(stamps), 3))
    state = rng.normal(0.0, sigma_m, 3) * [1, 1, 1.5]
    for k in range(len(stamps)):
        state = keep[k] * state + np.sqrt(1 - keep[k] ** 2) * rng.normal(0.0, sigma_m, 3) * [1, 1, 1.5]
        bias[k] = state
    return positions + bias + rng.normal(0.0, 0.3, (len(stamps), 3))

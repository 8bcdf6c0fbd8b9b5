"""Scenario files (TOML): schema, defaults, validation.

The keys of the issue's scenario format are fixed; optional keys carry documented
defaults.  Every mistake in a file is reported as one :class:`ScenarioError` whose
message names the file and the key, e.g.::

    scenarios/x.toml: robots[2].leader: robot 7 does not exist

Each section is described by a table ``{key: (type, default)}``; ``REQUIRED`` marks a
key without default.  Sections added by later features (``[link]``, ``[can]``, ...)
extend :data:`SECTIONS`.
"""
from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

REQUIRED = object()


class ScenarioError(ValueError):
    """A scenario file is malformed; the message is one line naming file and key."""


# --- schema -----------------------------------------------------------------------------
# Types: float accepts int; "pose" = [x, y, theta]; "xy" = [x, y]; "float2" = [a, b].
SECTIONS: dict[str, dict[str, tuple[str, Any]]] = {
    "scenario": {
        "name": ("str", REQUIRED),
        "duration": ("float+", REQUIRED),      # simulated seconds, upper bound
        "seed": ("int", 0),
    },
    "robot": {                                  # what the controller knows (Table 1)
        "mass": ("float+", 4.0),
        "inertia": ("float+", 2.5),
        "half_wheelbase": ("float+", 0.15),
        "wheel_radius": ("float+", 0.03),
        "max_wheel_torque": ("float+", 1.0),
        "body_radius": ("float+", 0.2),
        "castor_offset": ("float0", 0.0),      # d of eq. (14)/(22); 0 = slot from the axle centre
    },
    "plant": {                                  # the true robot where it differs
        "mass": ("float+", None),              # None = same as [robot]
        "inertia": ("float+", None),
        "disturbance": ("float0", 0.0),        # amplitude of bounded additive delta on (v', w')
        "disturbance_period": ("float+", 7.0),  # s, base period of the disturbance sinusoids
        "physics_rate_hz": ("float+", 1000.0),
        "pose_noise": ("float0", 0.0),         # std of localisation noise on x, y (m); theta gets /5
        "watchdog_timeout": ("float+", 0.1),   # s, axis watchdog (ODrive-like)
        "watchdog_brake": ("float0", 0.3),     # N m an expired axis brakes its wheel with
    },
    "control": {
        "rate_hz": ("float+", 100.0),
        "k1": ("float+", 3.0),                 # Kanayama gains, eq. (20)
        "k2": ("float+", 25.0),
        "k3": ("float+", 8.0),
        "beta": ("float+", 25.0),              # PI sliding-surface integral parameter, eq. (40)
        "k_v": ("float0", 4.0),                # switching gains k, eq. (44) (on v' and w')
        "k_w": ("float0", 4.0),
        "epsilon": ("float+", 0.05),           # boundary layer of sat(S, eps), eq. (55)
        "switching": ("choice:sat,sgn", "sat"),
        "anti_windup": ("bool", True),
    },
    "planner": {
        "max_speed": ("float+", 0.5),          # m/s
        "goal_tolerance": ("float+", 0.3),     # m
        "max_turn_rate": ("float+", 1.5),      # rad/s
        "k_att": ("float+", 1.0),              # attractive gain (conic beyond 1 m)
        "k_rep": ("float0", 2.0),              # Khatib repulsive gain
        "influence": ("float+", 2.5),          # rho_0: repulsion range beyond the body surfaces (m)
        "k_p": ("float+", 1.0),                # eq. (11) gains
        "k_theta": ("float+", 2.0),
        "vortex": ("bool", True),              # De Luca-Oriolo vortex term
        "max_accel": ("float+", 0.5),          # m/s^2, reference acceleration limit
    },
    "follower": {
        "safety_margin": ("float0", 0.3),      # m kept between body surfaces (obstacles, robots)
        "k_slot": ("float+", 1.0),             # slot-approach gain (1/s)
        "max_speed": ("float+", 1.0),          # m/s, follower reference speed limit
        "max_turn_rate": ("float+", 2.0),
        "max_accel": ("float+", 1.0),
        "staleness_limit": ("float+", 0.5),    # s: older leader pose -> controlled stop
        "prediction": ("bool", True),          # predict the leader's pose to "now"
        # a chain's slots turn with its root leader's heading (Agent.use_chain_frame: string
        # stable); false: each slot with its own leader's heading, eq. 22 link by link
        "chain_frame": ("bool", True),
    },
    "zenoh": {
        "router": ("bool", False),             # launch starts a Zenoh router; all connect to it
    },
    "link": {                                   # impairment of every Zenoh pose link
        "latency": ("float0", 0.0),            # s, mean one-way
        "jitter": ("float0", 0.0),             # s, standard deviation
        "drop": ("prob", 0.0),                 # long-run probability a sample is lost
        "burst": ("float0", 0.0),              # mean burst length (Gilbert-Elliott); 0 = iid
        "duplicate": ("prob", 0.0),            # probability a sample arrives twice
        "reorder": ("bool", True),             # jitter may reorder samples
    },
}
ROBOT_KEYS: dict[str, tuple[str, Any]] = {
    "id": ("int+", REQUIRED),
    "role": ("choice:leader,follower", REQUIRED),
    "start": ("pose", REQUIRED),
    "goal": ("xy", None),
    "leader": ("int+", None),
    "separation": ("float+", None),
    "bearing": ("float", None),
}
OBSTACLE_KEYS: dict[str, tuple[str, Any]] = {
    "center": ("xy", REQUIRED),
    "radius": ("float+", REQUIRED),
    "velocity": ("xy", (0.0, 0.0)),
}
OUTAGE_KEYS: dict[str, tuple[str, Any]] = {
    "robot": ("int+", 0),                       # the listening robot; 0 = every link
    "start": ("float0", REQUIRED),
    "duration": ("float+", REQUIRED),
}
CAN_FAULT_KEYS: dict[str, tuple[str, Any]] = {   # faults on one robot's CAN channel
    "robot": ("int+", REQUIRED),                # whose channel (its robot process applies it)
    "kind": ("choice:drop,delay,duplicate,corrupt,silent", REQUIRED),
    "start": ("float0", REQUIRED),              # scenario s
    "duration": ("float+", REQUIRED),           # s
    "probability": ("prob1", 1.0),              # per frame (drop, delay, duplicate, corrupt)
    "delay": ("float0", 0.02),                  # s, kind = "delay"
    "direction": ("choice:rx,tx,both", "rx"),   # rx = feedback to the robot, tx = its commands
}
PROCESS_FAULT_KEYS: dict[str, tuple[str, Any]] = {   # executed by `formation launch`
    "target": ("str", REQUIRED),                # "robot N" or "plant"
    "kind": ("choice:kill,stop,restart", REQUIRED),   # SIGKILL | SIGSTOP..SIGCONT | SIGKILL, start again
    "at": ("float0", REQUIRED),                 # scenario s (< [scenario] duration)
    "duration": ("float+", None),               # s, stop / restart only (required there)
}
ARRAYS = {"robots": ROBOT_KEYS, "obstacles": OBSTACLE_KEYS, "outages": OUTAGE_KEYS,
          "can_faults": CAN_FAULT_KEYS, "process_faults": PROCESS_FAULT_KEYS}


def process_fault_robot(target: str) -> int | None:
    """The robot id of a [[process_faults]] target ("robot 2" -> 2, "plant" -> None);
    ValueError if it is neither form."""
    t = target.strip()
    if t == "plant":
        return None
    m = re.fullmatch(r"robot\s*(\d+)", t)
    if not m:
        raise ValueError(t)
    return int(m.group(1))


# --- typed result -------------------------------------------------------------------------
@dataclass(frozen=True)
class RobotSpec:
    id: int
    role: str
    start: tuple[float, float, float]
    goal: tuple[float, float] | None = None
    leader: int | None = None
    separation: float | None = None
    bearing: float | None = None


@dataclass(frozen=True)
class ObstacleSpec:
    center: tuple[float, float]
    radius: float
    velocity: tuple[float, float] = (0.0, 0.0)

    @property
    def moving(self) -> bool:
        return self.velocity != (0.0, 0.0)


@dataclass(frozen=True)
class Scenario:
    path: str
    name: str
    duration: float
    seed: int
    robot: dict[str, Any]
    plant: dict[str, Any]
    control: dict[str, Any]
    planner: dict[str, Any]
    follower: dict[str, Any]
    robots: tuple[RobotSpec, ...]
    obstacles: tuple[ObstacleSpec, ...]
    extra: dict[str, Any] = field(default_factory=dict)   # validated sections added later

    def override(self, **sections: dict[str, Any]) -> "Scenario":
        """A copy with some keys of named sections replaced (not re-validated), e.g.
        ``scn.override(plant={"mass": 5.0}, link={"latency": 0.1})``."""
        fields: dict[str, Any] = {}
        extra = dict(self.extra)
        for name, values in sections.items():
            if name in extra:
                extra[name] = {**extra[name], **values}
            else:
                fields[name] = {**getattr(self, name), **values}
        return replace(self, extra=extra, **fields)

    def robot_by_id(self, rid: int) -> RobotSpec:
        for r in self.robots:
            if r.id == rid:
                return r
        raise KeyError(rid)

    @property
    def leaders(self) -> tuple[RobotSpec, ...]:
        return tuple(r for r in self.robots if r.role == "leader")

    def chain_order(self) -> tuple[RobotSpec, ...]:
        """Robots ordered so every follower comes after its leader."""
        done: list[RobotSpec] = []
        seen: set[int] = set()
        pending = list(self.robots)
        while pending:
            for r in list(pending):
                if r.role == "leader" or r.leader in seen:
                    done.append(r)
                    seen.add(r.id)
                    pending.remove(r)
        return tuple(done)


# --- validation -------------------------------------------------------------------------
def _check(value: Any, kind: str, where: str) -> Any:
    def fail(what: str) -> ScenarioError:
        return ScenarioError(f"{where}: {what}, got {value!r}")

    if kind.startswith("choice:"):
        options = kind.split(":", 1)[1].split(",")
        if value not in options:
            raise fail("expected one of " + ", ".join(repr(o) for o in options))
        return value
    if kind == "str":
        if not isinstance(value, str) or not value:
            raise fail("expected a non-empty string")
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise fail("expected true or false")
        return value
    if kind in ("int", "int+"):
        if isinstance(value, bool) or not isinstance(value, int):
            raise fail("expected an integer")
        if kind == "int+" and value < 0:
            raise fail("expected an integer >= 0")
        return value
    if kind in ("float", "float+", "float0"):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise fail("expected a number")
        value = float(value)
        if not math.isfinite(value):
            raise fail("expected a finite number")
        if kind == "float+" and value <= 0:
            raise fail("expected a number > 0")
        if kind == "float0" and value < 0:
            raise fail("expected a number >= 0")
        return value
    if kind in ("prob", "prob1"):
        value = _check(value, "float0", where)
        if value >= 1.0 and (kind == "prob" or value > 1.0):
            raise fail("expected a probability in [0, 1" + (")" if kind == "prob" else "]"))
        return value
    if kind in ("pose", "xy", "float2"):
        n = 3 if kind == "pose" else 2
        if not isinstance(value, list) or len(value) != n:
            raise fail(f"expected a list of {n} numbers")
        return tuple(_check(v, "float", f"{where}[{i}]") for i, v in enumerate(value))
    raise AssertionError(kind)


def _section(raw: Any, schema: dict[str, tuple[str, Any]], where: str) -> dict[str, Any]:
    if not isinstance(raw, dict):
        raise ScenarioError(f"{where}: expected a table")
    unknown = sorted(set(raw) - set(schema))
    if unknown:
        raise ScenarioError(f"{where}.{unknown[0]}: unknown key (known: {', '.join(schema)})")
    out: dict[str, Any] = {}
    for key, (kind, default) in schema.items():
        if key in raw:
            out[key] = _check(raw[key], kind, f"{where}.{key}")
        elif default is REQUIRED:
            raise ScenarioError(f"{where}.{key}: missing required key")
        else:
            out[key] = default
    return out


def parse(data: dict[str, Any], path: str = "<scenario>") -> Scenario:
    """Validate a decoded TOML document; raises ScenarioError naming file and key."""
    def err(where: str, what: str) -> ScenarioError:
        return ScenarioError(f"{path}: {where}: {what}")

    sections, arrays = _read(data, path, err)
    plant = dict(sections["plant"])
    plant["mass"] = plant["mass"] or sections["robot"]["mass"]
    plant["inertia"] = plant["inertia"] or sections["robot"]["inertia"]
    robots = _robots(arrays["robots"], err)
    by_id = {r.id: r for r in robots}
    _check_leaders(robots, by_id, err)
    for i, f in enumerate(arrays["can_faults"]):
        if f["robot"] not in by_id:
            raise err(f"can_faults[{i}].robot", f"robot {f['robot']} does not exist")
    _check_process_faults(arrays["process_faults"], by_id, sections["scenario"]["duration"], err)
    obstacles = tuple(ObstacleSpec(**o) for o in arrays["obstacles"])
    _check_starts(robots, obstacles, sections["robot"]["body_radius"], err)
    sc = sections["scenario"]
    return Scenario(
        path=path, name=sc["name"], duration=sc["duration"], seed=sc["seed"],
        robot=sections["robot"], plant=plant, control=sections["control"],
        planner=sections["planner"], follower=sections["follower"],
        robots=tuple(robots), obstacles=obstacles,
        extra={**{k: v for k, v in sections.items() if k not in
                  {"scenario", "robot", "plant", "control", "planner", "follower"}},
               **{k: tuple(v) for k, v in arrays.items() if k not in ("robots", "obstacles")}},
    )


def _read(data: dict[str, Any], path: str, err) -> tuple[dict, dict[str, list[dict[str, Any]]]]:
    """Every section and array of tables checked against its schema (defaults filled in)."""
    known = set(SECTIONS) | set(ARRAYS)
    for key in data:
        if key not in known:
            raise err(key, f"unknown section (known: {', '.join(sorted(known))})")
    try:
        sections = {
            name: _section(data.get(name, {}) if name != "scenario" else data.get(name),
                           schema, name)
            for name, schema in SECTIONS.items()
        }
        arrays: dict[str, list[dict[str, Any]]] = {}
        for name, schema in ARRAYS.items():
            items = data.get(name, [])
            if not isinstance(items, list):
                raise ScenarioError(f"{name}: expected an array of tables ([[{name}]])")
            arrays[name] = [_section(it, schema, f"{name}[{i}]") for i, it in enumerate(items)]
    except ScenarioError as e:
        raise ScenarioError(f"{path}: {e}") from None
    return sections, arrays


def _robots(items: list[dict[str, Any]], err) -> list[RobotSpec]:
    """The [[robots]]: unique ids, a leader's keys or a follower's, at least one leader."""
    robots: list[RobotSpec] = []
    ids: set[int] = set()
    for i, r in enumerate(items):
        where = f"robots[{i}]"
        if r["id"] in ids:
            raise err(f"{where}.id", f"duplicate robot id {r['id']}")
        ids.add(r["id"])
        if r["role"] == "leader":
            if r["goal"] is None:
                raise err(f"{where}.goal", "a leader needs a goal = [x, y]")
            for k in ("leader", "separation", "bearing"):
                if r[k] is not None:
                    raise err(f"{where}.{k}", "only followers have this key")
        else:
            for k in ("leader", "separation", "bearing"):
                if r[k] is None:
                    raise err(f"{where}.{k}", "missing required key for a follower")
            if r["goal"] is not None:
                raise err(f"{where}.goal", "only leaders have a goal")
        robots.append(RobotSpec(**r))
    if not robots:
        raise err("robots", "at least one [[robots]] entry is needed")
    if not any(r.role == "leader" for r in robots):
        raise err("robots", "no robot has role = \"leader\"")
    return robots


def _check_leaders(robots: list[RobotSpec], by_id: dict[int, RobotSpec], err) -> None:
    """Every follower's leader exists, is not itself, and the chain ends at a leader."""
    for i, r in enumerate(robots):
        if r.role != "follower":
            continue
        if r.leader not in by_id:
            raise err(f"robots[{i}].leader", f"robot {r.leader} does not exist")
        if r.leader == r.id:
            raise err(f"robots[{i}].leader", "a robot cannot follow itself")
        seen = {r.id}
        cur = by_id[r.leader]
        while cur.role == "follower":
            if cur.id in seen:
                raise err(f"robots[{i}].leader", f"cycle of leaders through robot {cur.id}")
            seen.add(cur.id)
            cur = by_id[cur.leader]


def _check_process_faults(faults: list[dict[str, Any]], by_id: dict[int, RobotSpec],
                          duration: float, err) -> None:
    """[[process_faults]]: a known target (normalised to "robot N" | "plant"), inside the
    run, a duration for stop/restart only, one fault at a time per target."""
    for i, f in enumerate(faults):
        where = f"process_faults[{i}]"
        try:
            rid = process_fault_robot(f["target"])
        except ValueError:
            raise err(f"{where}.target", f'expected "robot N" or "plant", got {f["target"]!r}') from None
        if rid is not None and rid not in by_id:
            raise err(f"{where}.target", f"no robot {rid}")
        f["target"] = "plant" if rid is None else f"robot {rid}"
        if f["at"] >= duration:
            raise err(f"{where}.at", f"expected a time < the scenario duration {duration:g} s, "
                      f"got {f['at']:g}")
        if f["kind"] == "kill" and f["duration"] is not None:
            raise err(f"{where}.duration", 'only kind = "stop" or "restart" has a duration')
        if f["kind"] != "kill" and f["duration"] is None:
            raise err(f"{where}.duration", f'missing required key for kind = "{f["kind"]}"')
    busy: dict[str, tuple[int, float]] = {}     # target -> (index, end of its last fault)
    for i, f in sorted(enumerate(faults), key=lambda x: (x[1]["at"], x[0])):
        j, until = busy.get(f["target"], (None, -math.inf))
        if f["at"] < until:
            raise err(f"process_faults[{i}].at", f"{f['target']} is still under process_faults[{j}] "
                      f"(until {'the end' if math.isinf(until) else f'{until:g} s'}), got {f['at']:g}")
        busy[f["target"]] = (i, math.inf if f["kind"] == "kill" else f["at"] + f["duration"])


def _check_starts(robots: list[RobotSpec], obstacles: tuple, body: float, err) -> None:
    """No robot starts inside an obstacle."""
    for i, r in enumerate(robots):
        for j, o in enumerate(obstacles):
            d = math.dist(r.start[:2], o.center)
            if d < o.radius + body:
                raise err(f"robots[{i}].start",
                          f"robot {r.id} starts inside obstacles[{j}] "
                          f"(distance {d:.2f} m < {o.radius + body:.2f} m)")


def load(path: str | Path) -> Scenario:
    """Read and validate a scenario file; every failure is a one-line ScenarioError."""
    p = str(path)
    try:
        with open(p, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise ScenarioError(f"{p}: no such file") from None
    except IsADirectoryError:
        raise ScenarioError(f"{p}: is a directory, expected a .toml file") from None
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{p}: not valid TOML: {e}") from None
    return parse(data, p)

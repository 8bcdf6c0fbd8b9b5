"""Zenoh key expressions of the formation team, in one place.

Layout (``<team>`` is a single key chunk, ``<id>`` a robot id as a decimal integer)::

    formation/<team>/robot/<id>/pose        Pose      (protocol.messages.Pose)
    formation/<team>/robot/<id>/status      Status    (protocol.messages.Status)
    formation/<team>/robot/<id>/near/<cx>/<cy>
                                            Pose, decimated (every NEAR_EVERY-th tick), on
                                            the coarse spatial cell (cx, cy) the robot is in
                                            (formation.core.neighbourhood; issue 14)
    formation/<team>/world/obstacles        Obstacles (protocol.messages.Obstacles)
    formation/<team>/world/truth            Truth     (plant ground truth, for the recorder)
    formation/<team>/alive/robot/<id>       liveliness token of one robot process
    formation/<team>/alive/plant            liveliness token of the plant process

Builders validate their arguments (raise ``ValueError``); parsers of received keys raise
``ProtocolError(kind="bad_key")``.
"""

from __future__ import annotations

import re
from typing import NamedTuple

from protocol.errors import ProtocolError

ROOT = "formation"
ROBOT_TOPICS = ("pose", "status")
WORLD_TOPICS = ("obstacles", "truth")

_TEAM_RE = re.compile(r"[A-Za-z0-9_\-]{1,64}\Z")
_ID_RE = re.compile(r"(0|[1-9][0-9]{0,9})\Z")
_CELL_RE = re.compile(r"(0|-?[1-9][0-9]{0,9})\Z")
MAX_CELL = 2**31 - 1
MAX_ROBOT_ID = 2**31 - 1


def check_team(team: str) -> str:
    """A team name is one key chunk of [A-Za-z0-9_-], 1..64 characters."""
    if not isinstance(team, str) or not _TEAM_RE.match(team):
        raise ValueError(f"invalid team name {team!r} (one chunk of [A-Za-z0-9_-], 1..64 chars)")
    return team


def check_robot_id(robot_id: int) -> int:
    if isinstance(robot_id, bool) or not isinstance(robot_id, int) or not 0 <= robot_id <= MAX_ROBOT_ID:
        raise ValueError(f"invalid robot id {robot_id!r} (integer 0..{MAX_ROBOT_ID})")
    return robot_id


def team_prefix(team: str) -> str:
    return f"{ROOT}/{check_team(team)}"


# --- builders ---------------------------------------------------------------------------

def robot_key(team: str, robot_id: int, topic: str) -> str:
    if topic not in ROBOT_TOPICS:
        raise ValueError(f"unknown robot topic {topic!r} (one of {ROBOT_TOPICS})")
    return f"{team_prefix(team)}/robot/{check_robot_id(robot_id)}/{topic}"


def pose_key(team: str, robot_id: int) -> str:
    return robot_key(team, robot_id, "pose")


def _check_cell(c: int) -> int:
    if isinstance(c, bool) or not isinstance(c, int) or not -MAX_CELL <= c <= MAX_CELL:
        raise ValueError(f"invalid cell index {c!r} (integer within +-{MAX_CELL})")
    return c


def near_key(team: str, robot_id: int, cx: int, cy: int) -> str:
    """Robot ``robot_id``'s decimated pose stream on the cell (cx, cy) it is in; under
    ``robot/<id>/**``, so the secure profile's ACL (robot N puts only its own keys) holds."""
    return f"{team_prefix(team)}/robot/{check_robot_id(robot_id)}/near/{_check_cell(cx)}/{_check_cell(cy)}"


def status_key(team: str, robot_id: int) -> str:
    return robot_key(team, robot_id, "status")


def obstacles_key(team: str) -> str:
    return f"{team_prefix(team)}/world/obstacles"


def truth_key(team: str) -> str:
    return f"{team_prefix(team)}/world/truth"


def alive_robot_key(team: str, robot_id: int) -> str:
    return f"{team_prefix(team)}/alive/robot/{check_robot_id(robot_id)}"


def alive_plant_key(team: str) -> str:
    return f"{team_prefix(team)}/alive/plant"


# --- wildcard selectors (for subscribers) ----------------------------------------------

def all_poses_key(team: str) -> str:
    return f"{team_prefix(team)}/robot/*/pose"


def near_cell_key(team: str, cx: int, cy: int) -> str:
    """Every robot's decimated pose stream on cell (cx, cy) (a neighbourhood subscription)."""
    return f"{team_prefix(team)}/robot/*/near/{_check_cell(cx)}/{_check_cell(cy)}"


def all_status_key(team: str) -> str:
    return f"{team_prefix(team)}/robot/*/status"


def robot_keys_of(team: str, robot_id: int) -> str:
    """Every data key of one robot: ``formation/<team>/robot/<id>/**``."""
    return f"{team_prefix(team)}/robot/{check_robot_id(robot_id)}/**"


def all_alive_robots_key(team: str) -> str:
    return f"{team_prefix(team)}/alive/robot/*"


def all_alive_key(team: str) -> str:
    return f"{team_prefix(team)}/alive/**"


def team_keys(team: str) -> str:
    return f"{team_prefix(team)}/**"


# --- parsers ----------------------------------------------------------------------------

class ParsedKey(NamedTuple):
    team: str
    kind: str                 # "pose" | "status" | "near" | "obstacles" | "truth" | "alive_robot" | "alive_plant"
    robot_id: int | None      # for pose/status/near/alive_robot


def _bad(key: object, why: str) -> ProtocolError:
    return ProtocolError(f"bad key {key!r}: {why}", "bad_key")


def _parse_id(key: str, chunk: str) -> int:
    if not _ID_RE.match(chunk):
        raise _bad(key, f"robot id {chunk!r} is not a decimal integer")
    rid = int(chunk)
    if rid > MAX_ROBOT_ID:
        raise _bad(key, f"robot id {rid} out of range")
    return rid


def parse_key(key: object) -> ParsedKey:
    """Parse any concrete key of the layout above (``str`` or ``zenoh.KeyExpr``)."""
    k = str(key)
    parts = k.split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        raise _bad(k, f"does not start with {ROOT}/<team>/")
    team = parts[1]
    if not _TEAM_RE.match(team):
        raise _bad(k, f"invalid team chunk {team!r}")
    rest = parts[2:]
    if len(rest) == 3 and rest[0] == "robot" and rest[2] in ROBOT_TOPICS:
        return ParsedKey(team, rest[2], _parse_id(k, rest[1]))
    if len(rest) == 5 and rest[0] == "robot" and rest[2] == "near":
        rid = _parse_id(k, rest[1])
        if not (_CELL_RE.match(rest[3]) and _CELL_RE.match(rest[4])):
            raise _bad(k, f"cell {rest[3]!r}/{rest[4]!r} is not two decimal integers")
        if abs(int(rest[3])) > MAX_CELL or abs(int(rest[4])) > MAX_CELL:
            raise _bad(k, "cell index out of range")
        return ParsedKey(team, "near", rid)
    if len(rest) == 2 and rest[0] == "world" and rest[1] in WORLD_TOPICS:
        return ParsedKey(team, rest[1], None)
    if len(rest) == 3 and rest[0] == "alive" and rest[1] == "robot":
        return ParsedKey(team, "alive_robot", _parse_id(k, rest[2]))
    if len(rest) == 2 and rest[0] == "alive" and rest[1] == "plant":
        return ParsedKey(team, "alive_plant", None)
    raise _bad(k, "not a formation key")


def robot_id_from_key(key: object) -> int:
    """Robot id of a pose/status/near/alive-robot key; ProtocolError(kind="bad_key") otherwise."""
    p = parse_key(key)
    if p.robot_id is None:
        raise _bad(str(key), "key does not name a robot")
    return p.robot_id

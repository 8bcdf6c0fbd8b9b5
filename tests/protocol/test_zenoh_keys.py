"""Key expressions: builders, parsers, and that the wildcards match what they should."""

import pytest
import zenoh
from hypothesis import given, strategies as st

from protocol import keys
from protocol.errors import ProtocolError

teams = st.from_regex(r"[A-Za-z0-9_\-]{1,64}", fullmatch=True)
rids = st.integers(0, keys.MAX_ROBOT_ID)


def test_layout():
    assert keys.pose_key("a", 3) == "formation/a/robot/3/pose"
    assert keys.status_key("a", 3) == "formation/a/robot/3/status"
    assert keys.obstacles_key("a") == "formation/a/world/obstacles"
    assert keys.truth_key("a") == "formation/a/world/truth"
    assert keys.alive_robot_key("a", 3) == "formation/a/alive/robot/3"
    assert keys.alive_plant_key("a") == "formation/a/alive/plant"


@given(teams, rids)
def test_parse_round_trip(team, rid):
    for key, kind in ((keys.pose_key(team, rid), "pose"), (keys.status_key(team, rid), "status"),
                      (keys.alive_robot_key(team, rid), "alive_robot")):
        assert keys.parse_key(key) == (team, kind, rid)
        assert keys.robot_id_from_key(zenoh.KeyExpr(key)) == rid
    assert keys.parse_key(keys.obstacles_key(team)) == (team, "obstacles", None)
    assert keys.parse_key(keys.truth_key(team)) == (team, "truth", None)
    assert keys.parse_key(keys.alive_plant_key(team)) == (team, "alive_plant", None)


@given(teams, st.integers(0, keys.MAX_ROBOT_ID - 1))
def test_wildcards_intersect_exactly_their_keys(team, rid):
    ke = zenoh.KeyExpr
    assert ke(keys.all_poses_key(team)).includes(ke(keys.pose_key(team, rid)))
    assert not ke(keys.all_poses_key(team)).includes(ke(keys.status_key(team, rid)))
    assert ke(keys.all_status_key(team)).includes(ke(keys.status_key(team, rid)))
    assert ke(keys.robot_keys_of(team, rid)).includes(ke(keys.pose_key(team, rid)))
    assert not ke(keys.robot_keys_of(team, rid)).includes(ke(keys.pose_key(team, rid + 1)))
    assert ke(keys.all_alive_key(team)).includes(ke(keys.alive_plant_key(team)))
    assert ke(keys.all_alive_robots_key(team)).includes(ke(keys.alive_robot_key(team, rid)))
    assert not ke(keys.team_keys(team)).includes(ke(keys.pose_key(team + "x", rid)))


@pytest.mark.parametrize("bad", [
    "", "formation", "formation/a", "other/a/robot/1/pose", "formation/a/robot/x/pose",
    "formation/a/robot/01/pose", "formation/a/robot/-1/pose", "formation/a/robot/1/twist",
    "formation/a/robot/99999999999/pose", "formation/a/world/x", "formation/a/alive/robot",
    "formation/a b/robot/1/pose", "formation/a/robot/1/pose/extra", "formation/*/robot/1/pose",
])
def test_bad_keys(bad):
    with pytest.raises(ProtocolError) as e:
        keys.parse_key(bad)
    assert e.value.kind == "bad_key"


def test_robot_id_from_world_key_is_error():
    with pytest.raises(ProtocolError):
        keys.robot_id_from_key(keys.obstacles_key("a"))


@pytest.mark.parametrize("team, rid", [("", 1), ("a/b", 1), ("a*", 1), ("x" * 65, 1),
                                       ("a", -1), ("a", True), ("a", 1.0), ("a", 2**31)])
def test_builders_validate(team, rid):
    with pytest.raises(ValueError):
        keys.pose_key(team, rid)


def test_near_keys_issue_14():
    """The decimated pose on a cell: under robot/<id>/** (the secure profile's ACL), one
    selector per cell for every robot, negative cells, bad chunks rejected."""
    import zenoh
    from protocol.errors import ProtocolError
    k = keys.near_key("t", 3, -2, 5)
    assert k == "formation/t/robot/3/near/-2/5"
    assert keys.parse_key(k) == ("t", "near", 3) and keys.robot_id_from_key(k) == 3
    assert zenoh.KeyExpr(keys.robot_keys_of("t", 3)).includes(zenoh.KeyExpr(k))
    assert zenoh.KeyExpr(keys.near_cell_key("t", -2, 5)).intersects(zenoh.KeyExpr(k))
    assert not zenoh.KeyExpr(keys.near_cell_key("t", -2, 4)).intersects(zenoh.KeyExpr(k))
    for bad in ("formation/t/robot/x1/near/0/0", "formation/t/robot/1/near/0/-0",
                "formation/t/robot/1/near/a/0", "formation/t/robot/1/near/0"):
        with pytest.raises(ProtocolError) as e:
            keys.parse_key(bad)
        assert e.value.kind == "bad_key"
    with pytest.raises(ValueError):
        keys.near_key("t", 1, 0.5, 0)

"""``/can/robot<N>`` in a launch's run.mcap: the launcher's candump logs on the scenario clock,
decoded with the DBC where a frame is one of its own (formation.run_records.can_msgs)."""
from __future__ import annotations

import json

import can
import pytest

from formation import run_records as rr
from formation.scenario import load
from protocol import can_codec as cc
from protocol import records

from stack_helpers import ROOT


def _line(ts: float, channel: str, msg: can.Message) -> str:
    arb = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    return f"({ts:.6f}) {channel} {arb}#{bytes(msg.data).hex().upper()} R\n"


def test_candump_logs_become_decoded_frames_on_the_scenario_clock(tmp_path):
    scn = load(ROOT / "scenarios" / "paper-static.toml")
    wall0, speed = 1_800_000_000.0, 2.0
    (tmp_path / "processes.json").write_text(json.dumps(
        {"epoch": 123.0, "wall_epoch": wall0, "speed": speed, "processes": []}))
    (tmp_path / "plant-checkpoint.json").write_text(json.dumps({"t0": 0.5}))   # clock s
    left, right = cc.axis_nodes(1)
    frames = [(wall0 + 0.5, cc.set_input_torque(right, 0.25)),
              (wall0 + 0.5, cc.encoder_estimates(left, 1.5, -0.75)),
              (wall0 + 1.0, cc.heartbeat(right, 0, 8)),
              (wall0 + 1.0, can.Message(arbitration_id=0x7F0, data=b"\x01\x02", is_extended_id=False)),
              (wall0 + 1.5, can.Message(arbitration_id=0x1ABCDE, data=b"", is_extended_id=True))]
    (tmp_path / "can-robot1.log").write_text(
        "".join(_line(ts, "f1-robot1", m) for ts, m in frames) + "not a frame line\n")
    msgs = rr.can_msgs(tmp_path, scn)
    assert [topic for _, topic, _ in msgs] == ["/can/robot1"] * len(frames)
    got = [json.loads(data) for _, _, data in msgs]
    # t = (ts - wall0) * speed - t0
    assert [g["t"] for g in got] == pytest.approx([0.5, 0.5, 1.5, 1.5, 2.5])
    assert [ns for ns, _, _ in msgs] == [records.log_time(g["t"]) for g in got]
    torque, enc, hb, foreign, ext = got
    assert torque["name"] == "Set_Input_Torque" and torque["node"] == right
    assert torque["signals"]["input_torque"] == pytest.approx(0.25)
    assert enc["name"] == "Get_Encoder_Estimates" and enc["node"] == left
    assert enc["signals"]["vel_estimate"] == pytest.approx(-0.75)
    assert hb["name"] == "Heartbeat" and hb["signals"]["axis_state"] == 8
    assert foreign["name"] == "" and foreign["node"] is None and foreign["data"] == "0102"
    assert ext["extended"] is True and ext["id"] == 0x1ABCDE and ext["name"] == ""
    assert records.schema_of("/can/robot1") == "formation.CanFrame"


def test_a_directory_without_processes_json_or_plant_start_has_no_can_channel(tmp_path):
    scn = load(ROOT / "scenarios" / "paper-static.toml")
    (tmp_path / "can-robot1.log").write_text("(1.000000) robot1 041#00 R\n")
    assert rr.can_msgs(tmp_path, scn) == []
    (tmp_path / "processes.json").write_text(json.dumps({"epoch": 1.0, "speed": 1.0}))
    assert rr.can_msgs(tmp_path, scn) == []          # no plant t0: the plant never started

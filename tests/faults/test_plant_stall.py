"""A stalling plant as seen by every robot at once: the feedback goes silent for 0.15 s
every 0.3 s, ten times (all five robots of chain-5, [[can_faults]] silent).  Each robot
holds (safe stop) and resumes again and again; the chain must neither collide nor reverse,
and must close up afterwards."""
import numpy as np
import pytest

from fault_helpers import SPEED, Stack, first_time, formation_error, safety, scenario

pytestmark = pytest.mark.slow
START, ON, PERIOD, COUNT = 3.0, 0.15, 0.3, 10


def test_flapping_feedback_on_every_robot(procs, tmp_path):
    extra = "\n".join(f"[[can_faults]]\nrobot = {r}\nkind = \"silent\"\nstart = {START + PERIOD * k:.2f}\n"
                      f"duration = {ON}\n" for k in range(COUNT) for r in range(1, 6))
    s = Stack(procs, tmp_path, scenario(tmp_path, extra, base="chain-5", name="stall"))
    end = START + PERIOD * COUNT
    try:
        s.start(run_until=1.0)
        s.wait_time(end + 8.0, timeout=(end + 8.0) / SPEED + 15)
        counters = {rid: s.latest_status(rid).counters for rid in s.ids}
        rcs = s.stop()
    finally:
        s.close()
    assert set(rcs.values()) == {0}, rcs
    t, state, tau, ids = s.plant_record()
    sf = safety(s.scn, state)
    fe = formation_error(s.scn, state, ids)
    win = (t >= START) & (t <= end + 8.0)
    vmin = float(state[win, :, 3].min())
    for i, rid in enumerate(ids):
        j = np.argmin(np.where(win, state[:, i, 3], np.inf))
        print(f"robot {rid}: min v {state[j, i, 3]:.3f} at t {t[j]:.2f}")
    close = {rid: first_time(t, fe[rid] < 0.1, end) for rid in fe}
    worst = {rid: round(float(fe[rid][win].max()), 2) for rid in fe}
    holds = {rid: counters[rid]["hold_ticks"] for rid in s.ids}
    print(f"\nchain-5, feedback silent {ON} s every {PERIOD} s x{COUNT} on all robots: hold ticks {holds}, "
          f"min speed {vmin:.3f} m/s, worst slot error {worst}, back in slot (< 0.1 m) after the last "
          f"gap {{{', '.join(f'{r}: ' + ('never' if c is None else f'{c - end:.2f}') for r, c in close.items())}}} s; {sf}")
    # they really held: each gap less the fix's E2E timeout (10 ticks)
    assert all(h >= COUNT * (ON - 0.12) * 100 for h in holds.values())
    assert sf["collisions"] == 0 and sf["min_robot_gap"] > 0.2
    assert vmin > -0.05                                    # nobody reverses
    assert all(c is not None and c - end <= 8.0 for c in close.values())

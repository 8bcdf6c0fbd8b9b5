"""Run observer for tests that start the stack's processes themselves (no launcher).

    python tests/deploy_observer.py --connect tcp/10.x.y.1:7447 --team T --robots 1,2,3 \
        --duration 120 [--allow-remote] [--timeout WALL_S] [--ca CA --cert PEM --key KEY]

A Zenoh *client* of the router (multicast scouting off, as every session of the project;
with --ca/--cert/--key the mTLS secure profile, identity = the certificate's CN).
Prints, one line each, on stdout:

* ``READY all`` once the plant's and every robot's liveliness token are alive;
* ``END <reason> t=<scenario s>`` when the run is over by the launcher's rule: scenario time
  (from the plant's truth) reached the duration, or every robot's status has said ``done``
  for ``formation.sim.SETTLE + 1`` s of scenario time;
* ``LOST <keys>`` (exit 1) if a token disappears during the run, ``TIMEOUT`` (exit 1) after
  ``--timeout`` wall seconds.

Everything is event-driven: the zenoh callbacks notify one condition variable.
"""
from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from formation.sim import SETTLE  # noqa: E402
from protocol import keys  # noqa: E402
from protocol.errors import ProtocolError  # noqa: E402
from protocol.messages import Status, Truth  # noqa: E402
from protocol.zenoh_config import (AliveWatcher, TlsFiles, client_config, open_session,  # noqa: E402
                                   secure_client_config)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="deploy_observer")
    ap.add_argument("--connect", action="append", required=True)
    ap.add_argument("--team", required=True)
    ap.add_argument("--robots", required=True, help="comma-separated robot ids")
    ap.add_argument("--duration", type=float, required=True, help="scenario duration (s)")
    ap.add_argument("--allow-remote", action="store_true")
    ap.add_argument("--ca", help="mTLS secure profile: CA, with --cert/--key (CN e.g. recorder)")
    ap.add_argument("--cert")
    ap.add_argument("--key")
    ap.add_argument("--timeout", type=float, default=600.0, help="wall s for the whole run")
    a = ap.parse_args(argv)
    ids = [int(x) for x in a.robots.split(",") if x]
    team = a.team
    deadline = time.monotonic() + a.timeout

    cond = threading.Condition()
    state = {"t": 0.0, "modes": {rid: "starting" for rid in ids}, "done_since": None}

    def on_status(sample) -> None:
        try:
            st = Status.decode(sample.payload)
        except ProtocolError:
            return
        with cond:
            if st.robot_id in state["modes"]:
                state["modes"][st.robot_id] = st.mode
            cond.notify_all()

    def on_truth(sample) -> None:
        try:
            tr = Truth.decode(sample.payload)
        except ProtocolError:
            return
        with cond:
            state["t"] = max(state["t"], tr.t)
            cond.notify_all()

    def on_alive(_key: str, _alive: bool) -> None:
        with cond:
            cond.notify_all()

    if a.ca:
        tls = TlsFiles(ca=a.ca, cert=a.cert, key=a.key)
        cfg = secure_client_config(a.connect, tls, allow_remote=a.allow_remote)
    else:
        cfg = client_config(a.connect, allow_remote=a.allow_remote)
    session = open_session(cfg)
    try:
        watcher = AliveWatcher(session, keys.all_alive_key(team), on_change=on_alive)
        subs = [session.declare_subscriber(keys.all_status_key(team), on_status),
                session.declare_subscriber(keys.truth_key(team), on_truth)]
        want = [keys.alive_plant_key(team)] + [keys.alive_robot_key(team, r) for r in ids]
        if not watcher.wait_all(want, timeout=max(0.0, deadline - time.monotonic())):
            print("TIMEOUT not ready:", sorted(set(want) - watcher.alive), flush=True)
            return 1
        print("READY all", flush=True)
        with cond:
            while True:
                lost = [k for k in want if not watcher.is_alive(k)]
                if lost:
                    print("LOST", *lost, flush=True)
                    return 1
                t = state["t"]
                if t >= a.duration:
                    print(f"END duration t={t:.2f}", flush=True)
                    return 0
                if all(m == "done" for m in state["modes"].values()):
                    if state["done_since"] is None:
                        state["done_since"] = t
                    if t - state["done_since"] >= SETTLE + 1.0:
                        print(f"END done t={t:.2f}", flush=True)
                        return 0
                else:
                    state["done_since"] = None
                rest = deadline - time.monotonic()
                if rest <= 0:
                    print(f"TIMEOUT t={t:.2f}", flush=True)
                    return 1
                cond.wait(timeout=rest)
    finally:
        try:
            for s in subs:
                s.undeclare()
            watcher.close()
        except Exception:
            pass
        session.close()


if __name__ == "__main__":
    raise SystemExit(main())

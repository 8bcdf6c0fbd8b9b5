"""All the benchmarks in one command: ``python -m benchmarks [--quick] [--out FILE]``.

Every figure is a ratio against a baseline measured in the same run (shared machines are
noisy):

====================  =============================================  ==========================
figure                measured                                       baseline (same run)
====================  =============================================  ==========================
loop timing           agents.loop.FixedRateLoop + a robot tick body   bare absolute-deadline
                      (benchmarks.loop_timing), 100 and 500 Hz        sleep loop, concurrently
pose age              formation launch of v_formation(3): leader      raw Zenoh put -> subscribe
                      publish -> follower receive, leader tick ->     of the same Pose payload,
                      follower torque frame (benchmarks.pose_age)     two processes
scale                 largest N of plant + N robot processes at       target 20; CPU per robot
                      100 Hz, 0 overruns, pose age p99 < 10 ms        process
                      (benchmarks.scale)
simulator speed       real-time factor of ``formation simulate``      bare plant integration
                      for 3, 10, 50, 200 robots (benchmarks.sim_speed)
codec and bus         encode+decode per frame (the codec compiled     hand-packed struct frame;
                      from formation.dbc); fallback bus loss-free     cantools' own codec;
                      rate; CAN bus load                              one robot's frames/s
====================  =============================================  ==========================

The loop-timing and raw-Zenoh processes run at the scheduling policy ``formation launch``
gives the robots (SCHED_FIFO at formation.launch.RT_ROBOT where permitted).

Order: codec/bus, simulator, loop timing (two rates back to back, robot and bare loop
concurrently), then the scale search; its first size is the pose-age run, with the raw
Zenoh baseline running alongside it (same time, same machine load).  Prints one summary table and writes ``benchmarks/results.json`` (or ``--out``).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import struct
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results.json"

TARGETS = {"loop_p99_ratio": 2.0, "pose_age_p99_ratio": 3.0, "robots": 20,
           "sim_rtf_3": 200.0, "sim_rtf_50": 20.0}


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# --- codec and bus ---------------------------------------------------------------------------
def codec_bus(quick: bool) -> dict:
    import can

    from benchmarks import protocol_bench as pb
    from protocol import can_codec as c
    from protocol.busload import BITRATES, bus_load, robot_traffic

    n = 500 if quick else 20000
    rows = {name: {"encode_us": e, "decode_us": d, "sum_us": e + d} for name, e, d in pb._codec_costs(n)}
    # baseline: the same Set_Input_Torque frame packed and unpacked by hand (struct + can.Message)
    node = 4
    t0 = time.perf_counter()
    for _ in range(n):
        msg = can.Message(arbitration_id=node << 5 | 0x0E, data=struct.pack("<f", 0.75), is_extended_id=False)
    t1 = time.perf_counter()
    for _ in range(n):
        _ = (msg.arbitration_id >> 5, msg.arbitration_id & 0x1F, struct.unpack_from("<f", msg.data)[0])
    t2 = time.perf_counter()
    base = {"encode_us": (t1 - t0) / n * 1e6, "decode_us": (t2 - t1) / n * 1e6}
    base["sum_us"] = base["encode_us"] + base["decode_us"]
    # and cantools' own generic codec on the same frame (what can_codec.Layout replaces)
    ref_name, ref_values = c.NAME_SET_INPUT_TORQUE, {"Input_Torque": 0.75}
    t0 = time.perf_counter()
    for _ in range(n):
        msg = can.Message(arbitration_id=node << 5 | 0x0E, data=c.reference_encode(ref_name, ref_values),
                          is_extended_id=False)
    t1 = time.perf_counter()
    for _ in range(n):
        _ = c.reference_decode(ref_name, msg.data)
    t2 = time.perf_counter()
    ref = {"encode_us": (t1 - t0) / n * 1e6, "decode_us": (t2 - t1) / n * 1e6}
    ref["sum_us"] = ref["encode_us"] + ref["decode_us"]
    torque = rows[c.NAME_SET_INPUT_TORQUE]

    streams = robot_traffic(100.0)
    frames_per_robot = sum(s.frames_per_s for s in streams)
    step_s = 0.2 if quick else 0.5
    rates = (1_000, 5_000, 20_000) if quick else (1_000, 2_000, 5_000, 10_000, 20_000, 50_000, 100_000, 200_000, None)
    steps, best, first_loss = [], 0.0, None
    for rate in rates:
        achieved, sent, lost = pb._rate_step(rate, step_s)
        steps.append({"target": rate, "achieved": achieved, "sent": sent, "lost": lost})
        if lost == 0:
            best = max(best, achieved)
        elif first_loss is None:
            first_loss = achieved
    load = {f"{b // 1000}k": bus_load(streams, b) for b in BITRATES}
    return {
        "codec_us": rows, "codec_baseline_struct_us": base, "codec_cantools_us": ref,
        "set_input_torque_ratio": torque["sum_us"] / base["sum_us"],
        "set_input_torque_vs_cantools": torque["sum_us"] / ref["sum_us"],
        "codec_mean_sum_us": float(np.mean([r["sum_us"] for r in rows.values()])),
        "fallback_bus": {"steps": steps, "loss_free_fps": best, "first_loss_fps": first_loss,
                         "robot_fps": frames_per_robot, "headroom_robots": best / frames_per_robot},
        "bus_load_one_robot": load,
        "robots_per_bus_at_100pct": {k: 1.0 / v for k, v in load.items()},
    }


# --- simulator -------------------------------------------------------------------------------
def simulator(quick: bool) -> dict:
    from benchmarks.sim_speed import measure
    from formation.generate import v_formation

    sizes = (3, 10) if quick else (3, 10, 50, 200)
    duration = 2.0 if quick else 30.0
    rows = {}
    for n in sizes:
        r = measure(v_formation(n, duration=duration), duration)
        r["ratio_to_plant_only"] = r["real_time_factor"] / r["plant_only_rtf"]
        rows[str(n)] = r
        log(f"  simulate {n:>3} robots: {r['real_time_factor']:.1f}x real time "
            f"({r['us_per_robot_tick']:.1f} us/robot-tick; plant alone {r['plant_only_rtf']:.0f}x)")
    ns = np.array([rows[k]["robots"] for k in rows], float)
    cost = np.array([1.0 / rows[k]["real_time_factor"] for k in rows])     # wall s per sim s
    growth = float(np.polyfit(np.log(ns), np.log(cost), 1)[0]) if len(ns) > 1 else None
    return {"sizes": rows, "sim_seconds": duration, "cost_growth_exponent": growth}


# --- the whole run ---------------------------------------------------------------------------
def run(quick: bool, scale_sizes, scale_duration: float, loop_duration: float,
        out_dir: Path | None, rt_priority: int | None = None, keep_going: bool = False) -> dict:
    from benchmarks import loop_timing, pose_age, scale

    prio = loop_timing.default_priority(rt_priority)

    res: dict = {"meta": {"started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                          "quick": quick, "cpus": os.cpu_count(), "python": platform.python_version(),
                          "machine": platform.platform(), "load_avg_start": _load(),
                          "rt_priority": prio}}
    t_all = time.monotonic()

    log("codec and bus ...")
    res["codec_bus"] = codec_bus(quick)
    res["codec_bus"]["load_avg_after"] = _load()

    log("simulator speed ...")
    res["simulator"] = simulator(quick)
    res["simulator"]["load_avg_after"] = _load()

    log(f"loop timing ({loop_duration:g} s per rate, robot and bare loops concurrently) ...")
    res["loop"] = loop_timing.run((100.0, 500.0), loop_duration, prio)
    res["loop"]["load_avg_after"] = _load()
    log(loop_timing.table({k: v for k, v in res["loop"].items() if k != "load_avg_after"}))

    base = out_dir or Path(tempfile.mkdtemp(prefix="bench-launch-"))
    log(f"scale search {list(scale_sizes)} ({scale_duration:g} s each, runs in {base}); "
        f"the raw Zenoh baseline runs alongside the first size ...")
    try:
        sc = scale.search(scale_sizes, scale_duration, base, log=lambda s: log("  " + s),
                          alongside_first=lambda: pose_age.raw_zenoh(scale_duration, rt_priority=prio),
                          keep_going=keep_going)
    finally:
        if out_dir is None:
            shutil.rmtree(base, ignore_errors=True)
    sc["load_avg_after"] = _load()
    if "result" not in sc["alongside"]:
        raise RuntimeError(f"raw Zenoh baseline failed: {sc['alongside'].get('error')}")
    raw = sc.pop("alongside")["result"]
    res["scale"] = sc
    first = sc["sizes"][0]
    stack = first["pose_age_ms"]
    res["pose_age"] = {
        "raw_zenoh_ms": raw, "stack_run": f"formation launch v-formation-{first['robots']}, "
        f"{first['duration_s']:g} s, 100 Hz", "stack_ms": stack,
        "ratio_p99": {k: (stack[k]["p99"] / raw["p99"]) if stack[k]["p99"] is not None else None
                      for k in (*scale.AGES, "e2e_excess")},
        "ratio_p50": {k: (stack[k]["p50"] / raw["p50"]) if stack[k]["p50"] is not None else None
                      for k in (*scale.AGES, "e2e_excess")},
    }
    res["meta"]["wall_s"] = time.monotonic() - t_all
    res["meta"]["load_avg_end"] = _load()
    res["summary"] = summary(res)
    return res


def _fmt(x, f="{:.2f}") -> str:
    return "-" if x is None else f.format(x)


def _met(ok) -> str:
    return "-" if ok is None else ("yes" if ok else "NO")


def summary(res: dict) -> list[dict]:
    rows = []

    def add(figure, value, baseline, ratio, target, met):
        rows.append({"figure": figure, "value": value, "baseline": baseline, "ratio": ratio,
                     "target": target, "met": met})

    for rate in ("100Hz", "500Hz"):
        r = res["loop"][rate]
        rj, bj = r["robot"]["jitter_ms"], r["bare"]["jitter_ms"]
        add(f"loop {rate} period jitter p50/p99/max (ms)",
            f"{rj['p50']:.3f} / {rj['p99']:.3f} / {rj['max']:.3f}",
            f"{bj['p50']:.3f} / {bj['p99']:.3f} / {bj['max']:.3f}",
            f"{r['ratio_p99']:.2f}x (p99)", "<= 2x", r["ratio_p99"] <= TARGETS["loop_p99_ratio"])
        add(f"loop {rate} overruns / ticks", f"{r['robot']['overruns']} / {r['robot']['ticks']}",
            f"{r['bare']['overruns']} / {r['bare']['ticks']}", "", "", None)
    pa = res["pose_age"]
    raw = pa["raw_zenoh_ms"]
    names = {"e2e": "pose age: leader tick -> follower torque frame on CAN",
             "pub_rx": "pose age: leader put -> follower receive",
             "tick_rx": "pose age: leader tick -> follower receive",
             "use": "pose age: leader tick -> follower tick using it",
             "e2e_excess": "pose age: e2e beyond the scheduled phase offset"}
    for k in ("e2e", "e2e_excess", "use", "tick_rx", "pub_rx"):
        s = pa["stack_ms"][k]
        ratio = pa["ratio_p99"][k]
        add(f"{names[k]} p50/p99/max (ms)",
            "-" if s["p99"] is None else f"{s['p50']:.2f} / {s['p99']:.2f} / {s['max']:.2f}",
            f"{raw['p50']:.2f} / {raw['p99']:.2f} / {raw['max']:.2f} (raw Zenoh)",
            "-" if ratio is None else f"{ratio:.2f}x (p99)", "<= 3x",
            None if ratio is None else ratio <= TARGETS["pose_age_p99_ratio"])
    sc = res["scale"]
    last_ok = next((r for r in reversed(sc["sizes"]) if r["passed"]), None)
    cpu = last_ok["cpu_per_robot_mean"] if last_ok else None
    add(f"robots at 100 Hz, 0 overruns, pose age ({sc['age_criterion']}) p99 < 10 ms",
        f"{sc['max_robots']}" + (f" (fails at {sc['first_failure']})" if sc["first_failure"] else ""),
        f"{os.cpu_count()} CPUs", "", f">= {TARGETS['robots']}", sc["max_robots"] >= TARGETS["robots"])
    for r in sc["sizes"]:
        b = r.get("bare_loop_alongside") or {}
        a = r["pose_age_ms"]
        add(f"  N={r['robots']}: robot overruns; pose age p99 put->rx / tick->torque (ms)",
            f"{r['overruns_total']} in {r['robots']}x{r['min_ticks']} ticks; "
            f"{_fmt(a['pub_rx']['p99'])} / {_fmt(a['e2e']['p99'])}",
            f"bare loop alongside: {b.get('overruns')} overruns, jitter p99 "
            f"{_fmt((b.get('jitter_ms') or {}).get('p99'), '{:.3f}')} ms", "",
            "", r["passed"])
    by = sc["max_robots_by_age_criterion"]
    add("  same, by pose age use / e2e; without an age limit",
        f"{by['use']} / {by['e2e']}; {sc['max_robots_without_age_criterion']}", "", "", "", None)
    if last_ok:
        add(f"CPU per robot process at N={last_ok['robots']} (mean / max; plant)",
            f"{cpu:.1%} / {last_ok['cpu_per_robot_max']:.1%}; plant {last_ok['cpu_plant']:.1%}"
            if cpu is not None else "-", "1 CPU = 100 %", "", "", None)
        th = last_ok.get("cpu_per_robot_by_thread") or {}
        if th:
            add(f"  by thread at N={last_ok['robots']} (main = control loop; python = Zenoh callbacks)",
                ", ".join(f"{k} {v:.1%}" for k, v in list(th.items())[:5]), "", "", "", None)
    sim = res["simulator"]
    for n, r in sim["sizes"].items():
        tgt = {"3": TARGETS["sim_rtf_3"], "50": TARGETS["sim_rtf_50"]}.get(n)
        add(f"simulate {n} robots real-time factor", f"{r['real_time_factor']:.1f}x",
            f"{r['plant_only_rtf']:.0f}x (plant alone)", f"{r['ratio_to_plant_only']:.2f}",
            f">= {tgt:g}x" if tgt else "", (r["real_time_factor"] >= tgt) if tgt else None)
    if sim["cost_growth_exponent"] is not None:
        add("simulator cost growth (wall per sim s ~ N^a)", f"a = {sim['cost_growth_exponent']:.2f}",
            "", "", "", None)
    cb = res["codec_bus"]
    t = cb["codec_us"]["Set_Input_Torque"]
    b = cb["codec_baseline_struct_us"]
    add("Set_Input_Torque encode+decode (us/frame)", f"{t['sum_us']:.1f}",
        f"{b['sum_us']:.1f} (struct by hand)", f"{cb['set_input_torque_ratio']:.1f}x", "", None)
    if "codec_cantools_us" in cb:
        add("  the same frame through cantools' own codec (us/frame)", f"{cb['codec_cantools_us']['sum_us']:.1f}",
            "", f"{cb['set_input_torque_vs_cantools']:.2f}x ours/cantools", "", None)
    add("all CAN messages encode+decode, mean (us/frame)", f"{cb['codec_mean_sum_us']:.1f}", "", "", "", None)
    fb = cb["fallback_bus"]
    add("fallback bus loss-free rate (frames/s)", f"{fb['loss_free_fps']:.0f}",
        f"{fb['robot_fps']:.0f} (one robot at 100 Hz)", f"{fb['headroom_robots']:.0f}x", "", None)
    for k, v in cb["bus_load_one_robot"].items():
        add(f"CAN bus load of one robot at {k}bit/s", f"{100 * v:.1f} %", "", "", "", None)
    return rows


def table(rows: list[dict]) -> str:
    cols = ("figure", "value", "baseline", "ratio", "target", "met")
    fmt = [[r["figure"], r["value"], r["baseline"], r["ratio"], r["target"], _met(r["met"])] for r in rows]
    w = [max(len(c), *(len(str(x[i])) for x in fmt)) for i, c in enumerate(cols)]
    line = lambda xs: "| " + " | ".join(str(x).ljust(w[i]) for i, x in enumerate(xs)) + " |"
    return "\n".join([line(cols), "|" + "|".join("-" * (n + 2) for n in w) + "|", *(line(x) for x in fmt)])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="tiny durations (smoke test): seconds instead of minutes, numbers not meaningful")
    ap.add_argument("--out", default=None, help=f"results JSON (default {RESULTS.relative_to(ROOT)})")
    ap.add_argument("--scale-sizes", default=None, help="robot counts to try, upward (default 3,6,10,15,20,25)")
    ap.add_argument("--scale-duration", type=float, default=None, help="s per scale run (default 60)")
    ap.add_argument("--loop-duration", type=float, default=None, help="s per loop rate (default 60)")
    ap.add_argument("--rt-priority", type=int, default=None,
                    help="SCHED_FIFO priority of the loop and raw-Zenoh baseline processes "
                    "(default: the robots' priority in formation launch; 0 = SCHED_OTHER)")
    ap.add_argument("--scale-keep-going", action="store_true",
                    help="run every scale size, past the first failure (the trend of CPU and overruns)")
    ap.add_argument("--runs-dir", default=None, help="keep the launch runs here (default: a temp dir)")
    a = ap.parse_args(argv)
    sizes = a.scale_sizes or ("3" if a.quick else "3,6,10,15,20,25")
    res = run(a.quick, tuple(int(s) for s in sizes.split(",")),
              a.scale_duration or (5.0 if a.quick else 60.0),
              a.loop_duration or (2.0 if a.quick else 60.0),
              Path(a.runs_dir) if a.runs_dir else None, a.rt_priority, a.scale_keep_going)
    out = Path(a.out) if a.out else RESULTS
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2, default=float) + "\n")
    print(table(res["summary"]))
    print(f"\nload average start {res['meta']['load_avg_start']} end {res['meta']['load_avg_end']} "
          f"({res['meta']['cpus']} CPUs); {res['meta']['wall_s']:.0f} s; wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

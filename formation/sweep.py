"""Formation error against link latency and loss, prediction on and off (in-process).

    formation sweep SCENARIO [--out DIR] [--latency 0,0.05,0.1,0.2,0.4]
                             [--drop 0,0.2,0.4,0.6] [--burst 3] [--jitter 0.0]

Each cell is one deterministic ``formation simulate`` run of the scenario with the
[link] section replaced; the value is the worst follower's formation_error_rms.  Writes
DIR/sweep.json and DIR/sweep.png and prints the table.
"""
from __future__ import annotations

import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from .scenario import load


def with_link(scn, prediction: bool, **link):
    return scn.override(link=link, follower={"prediction": prediction})


def _cell(args):
    path, latency, drop, burst, jitter, prediction = args
    from . import sim
    from .metrics import compute_metrics
    scn = with_link(load(path), prediction, latency=latency, drop=drop, burst=burst,
                    jitter=jitter)
    r = sim.run(scn)
    m = compute_metrics(scn, r.cols, r.wall_time)
    fe = [x["formation_error_rms"] for x in m["robots"].values() if x["role"] == "follower"]
    return {"latency": latency, "drop": drop, "burst": burst, "jitter": jitter,
            "prediction": prediction, "formation_error_rms": max(fe),
            "collisions": m["collisions"], "leader_reached_goal": any(
                x.get("reached_goal") for x in m["robots"].values())}


def run_sweep(path, latencies, drops, burst=3.0, jitter=0.0, workers=2, progress=True):
    cells = [(str(path), lat, d, burst, jitter, p) for p in (True, False)
             for d in drops for lat in latencies]
    rows = []
    with ProcessPoolExecutor(max_workers=workers) as ex:
        for i, row in enumerate(ex.map(_cell, cells), 1):
            rows.append(row)
            if progress:
                print(f"\r  sweep {i}/{len(cells)}", end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    return rows


def table(rows, latencies, drops) -> str:
    lines = []
    for pred in (True, False):
        lines.append(f"formation_error_rms (m), worst follower, prediction "
                     f"{'on' if pred else 'off'}")
        lines.append("drop \\ latency " + "".join(f"{lat * 1e3:>9.0f}ms" for lat in latencies))
        for d in drops:
            cells = {r["latency"]: r for r in rows if r["drop"] == d and r["prediction"] == pred}
            lines.append(f"{d * 100:>13.0f} % " + "".join(
                f"{cells[lat]['formation_error_rms']:>10.3f}"
                + ("!" if cells[lat]["collisions"] else " ") for lat in latencies))
        lines.append("")
    lines.append("! = at least one collision")
    return "\n".join(lines)


def plot(rows, latencies, drops, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    fig = Figure(figsize=(7.5, 4.8))
    ax = fig.add_subplot()
    colors = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown"]
    for i, d in enumerate(drops):
        for pred, style in ((True, "-o"), (False, "--x")):
            pts = sorted((r["latency"], r["formation_error_rms"]) for r in rows
                         if r["drop"] == d and r["prediction"] == pred)
            ax.plot([p[0] * 1e3 for p in pts], [p[1] for p in pts], style,
                    color=colors[i % len(colors)],
                    label=f"drop {d * 100:.0f} %, prediction {'on' if pred else 'off'}")
    ax.set_xlabel("one-way latency of the leader-pose link (ms)")
    ax.set_ylabel("worst follower formation error, rms (m)")
    ax.set_title("Formation error vs latency and loss (Gilbert-Elliott bursts)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def cmd_sweep(args) -> int:
    from protocol.errors import UsageError
    try:
        latencies = [float(x) for x in args.latency.split(",")]
        drops = [float(x) for x in args.drop.split(",")]
    except ValueError:
        raise UsageError("--latency and --drop take comma-separated numbers") from None
    if any(x < 0 for x in latencies) or any(not 0 <= d < 1 for d in drops):
        raise UsageError("latencies must be >= 0 and drop rates in [0, 1)")
    scn = load(args.scenario)
    out = Path(args.out) if args.out else Path("results") / f"{scn.name}-sweep"
    out.mkdir(parents=True, exist_ok=True)
    rows = run_sweep(args.scenario, latencies, drops, args.burst, args.jitter,
                     workers=args.workers)
    (out / "sweep.json").write_text(json.dumps(rows, indent=2))
    plot(rows, latencies, drops, out / "sweep.png")
    print(table(rows, latencies, drops))
    print(f"wrote {out / 'sweep.json'} and {out / 'sweep.png'}")
    return 0


def register_cli(sub) -> None:
    p = sub.add_parser("sweep", help="formation error vs link latency/loss, in-process")
    p.add_argument("scenario")
    p.add_argument("--out")
    p.add_argument("--latency", default="0,0.05,0.1,0.2,0.4", help="seconds, comma-separated")
    p.add_argument("--drop", default="0,0.2,0.4,0.6", help="loss rates, comma-separated")
    p.add_argument("--burst", type=float, default=3.0, help="mean burst length (samples)")
    p.add_argument("--jitter", type=float, default=0.0, help="s, standard deviation")
    p.add_argument("--workers", type=int, default=2)
    p.set_defaults(func=cmd_sweep)

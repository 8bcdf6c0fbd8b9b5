"""`formation launch SCENARIO [--out DIR] [--speed X]`: the whole stack as OS processes.

Starts the plant and one process per robot (and a Zenoh router when asked: ``--router``
or ``[zenoh] router = true`` in the scenario), all on one shared clock (``--epoch`` =
the launcher's time.monotonic(), ``--speed``).  Zenoh: every process is a peer on
127.0.0.1 that connects to the launcher's listening endpoint (or to the router);
multicast scouting is off everywhere (protocol.zenoh_config).  ``--secure`` (issue 13,
formation/secure.py): a per-run CA and certificate per process, an mTLS router on
``tls/127.0.0.1`` with the run's ACL, every process (launcher too) its client.

Readiness through liveliness only: the launcher waits until the plant's and every
robot's token are alive (a robot declares its token once its axes are armed), the plant
then picks the start time.  Progress (simulated time, per-robot mode) goes to stderr:
one updating line on a tty, a line every few seconds otherwise.

The run ends at the scenario duration (the plant's truth time, or the shared clock when
no truth comes: the plant is down), or once every robot has been done for
``SETTLE`` s (formation.core.end_rule), or on Ctrl-C (exit 130).  A process that dies unplanned does
not end it (the robots detect a dead leader or plant and make their safe stop): the exit
is recorded, and the launcher exits 1 at the end with its last log lines;
``--on-exit stop`` stops everything at the first exit instead (and on a live process's
token missing for LIVELINESS_GRACE s).  ``--respawn [N]`` starts a robot or the plant
that died unplanned (after the start) again after ``--respawn-delay`` wall s, at most N
times per process, through the restart fault's code path (a robot joins from where it
stands, the plant resumes from its checkpoint).  The rule: a respawned death still
counts -- it is in ``launch.exits`` (``respawned: true``), metrics.json says
``complete: false`` ("child died: robot3 (SIGKILL), respawned") and the exit status is 1.  A lost token of a live process (e.g. frozen
longer than the 1 s Zenoh lease) is logged once, and once more when it is back.  Without
a robot process left, without the Zenoh router, or after a death before the start (the
plant starts the clock only once every robot is there), the run stops.

Fault plans: the scenario's ``[[process_faults]]`` (``target`` "robot N" | "plant",
``kind`` kill | stop | restart, ``at``, ``duration``) are applied on the scenario clock
(``(time.monotonic() - epoch) * speed - t0``, t0 from the plant's truth): kill = SIGKILL;
stop = SIGSTOP, SIGCONT after ``duration``; restart = SIGKILL, then the same command
line again after ``duration`` (the plant's with ``--resume``: it goes on from its
checkpoint; a robot joins the running grid by itself).  A planned kill is no failure.

Exit status: 130 interrupted > 1 a child died unplanned (or failed, or never got ready)
> 3 collisions or envelope violations in metrics.json > 0.  Stopping: SIGCONT (a
SIGSTOPped child ignores the rest), SIGINT to the robots, then to the plant (and the
router), each followed by SIGTERM and SIGKILL after bounded waits; every child also
gets PR_SET_PDEATHSIG so none outlives a killed launcher.

DIR receives: ``processes.json`` (as soon as the processes start), ``logs/*.log``,
``can-robot<N>.log`` (candump format, python-can's logger, one per channel, written by
a passive listener in the launcher), per-process ``timing-*.json``, the records each
process streams while it runs (``plant.mcap``, ``robot<N>.mcap``, restarts in further
segments; protocol.records) and their ``.npz`` copies written at exit, ``run.mcap``
(every segment merged, plus ``/faults``), and, merged by control tick, ``trajectory.csv`` and
``metrics.json`` with the schema of ``formation simulate`` plus a ``launch`` key (loop
timing, overruns, leader-pose age, ``events``: liveliness lost/back, exits, faults, each
``{"t", "what", "process", "pid"}``; ``exits``: the unplanned ones), ``faults`` (one
entry per [[process_faults]] entry: kind, target, at, applied_at, ended_at, pid and per
follower ``back_in_slot_after``), ``complete`` and ``incomplete_reason``; the same
figures and ``loop_timing.png``.  The merge (records read by formation.run_records)
rests on the plant's truth: a robot killed for good has its stream up to within a flush
period (0.5 s) of the kill, its reference columns are NaN after it; a restarted robot's
or plant's record is its segments in order.  The plant's truth samples the launcher
received (10 Hz) go to ``truth-launcher.npz``; the merge fills the ticks no plant stream
holds from them (``launch.truth_filled_ticks``).
"""
from __future__ import annotations

# The package, a module per job: children (start, stop), supervisor ([[process_faults]],
# exits, --respawn, liveliness), progress (stderr line, status/truth callbacks), canlog,
# launcher (launch() as named steps), merge (records -> trajectory columns), finish
# (metrics.json, run.mcap, figures), command (the CLI).
from .canlog import CanLog  # noqa: F401
from .children import LOG_TAIL, STOP_WAITS, Child, exit_desc, stop_children  # noqa: F401
from .command import add_arguments, register_cli, run  # noqa: F401
from .finish import IN_SLOT, fault_report, finish, launch_extras, write_loop_figure  # noqa: F401
from .launcher import (CLOCK_END_GRACE, ON_EXIT, READY_TIMEOUT, RT_PLANT, RT_ROBOT,  # noqa: F401
                       launch)
from .merge import (LEAD_FILL_TICKS, TRUTH_FILE, TRUTH_GAP, _ffill, _interp,  # noqa: F401
                    _truth_at, merge, save_truth)
from .progress import Progress, _on_status, _on_truth  # noqa: F401
from .supervisor import (LIVELINESS_GRACE, LOST_CONFIRM, RESPAWN_DELAY, RESPAWN_MAX,  # noqa: F401
                         Supervisor)

"""The Ray executor of an anneal sweep (`anneal sweep run FILE --ray ADDRESS`).

The plan (`anneal sweep plan FILE --json`, written by `anneal sweep run` to OUT/plan.json) is a
list of stages with their dependencies and CPU needs. Each stage becomes one Ray task that runs
`anneal sweep stage FILE ID` on whichever node Ray picks, in the sweep's working directory, so
every node must see the repository and the sweep's `out` folder at the same paths (one machine,
or NFS / a shared filesystem on a cluster). A task's dependencies are the tasks of the stages it
reads, passed as Ray object references.

A node that dies takes its tasks with it; Ray runs them again elsewhere (`--retries`, system
failures only), and the stage resumes what the lost node left (a run from its newest
checkpoint). A stage that fails for a real reason (its `anneal` exits non-zero: a bad config, a
missing file) is not retried: the sweep stops with that stage's error.

Needs python-sim's `ray` extra: `pip install -e 'python-sim[ray]'`.
"""

from __future__ import annotations

import argparse
import ctypes
import os
import signal
import subprocess
import sys
import time
from typing import Any


class StageFailed(RuntimeError):
    """A stage's `anneal` exited non-zero: its own error, not the cluster's."""


def _die_with_parent() -> None:
    # The stage's process dies with the Ray worker that runs it (a lost node leaves no orphan
    # training into the run directory the retry takes over).
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def run_stage(anneal: str, sweep: str, cwd: str, stage_id: str, env: dict[str, str]) -> tuple[str, str, float]:
    """Runs one stage as its own process, with the driver's `env` on top of the node's; returns
    (id, its last output line, seconds)."""
    t0 = time.monotonic()
    r = subprocess.run(
        [anneal, "sweep", "stage", sweep, stage_id],
        cwd=cwd,
        env={**os.environ, **env},
        capture_output=True,
        text=True,
        preexec_fn=_die_with_parent,
    )
    if r.returncode != 0:
        msg = (r.stderr.strip() or r.stdout.strip())[-4000:]
        raise StageFailed(f"stage {stage_id} failed (exit {r.returncode}): {msg}")
    last = r.stdout.strip().splitlines()[-1] if r.stdout.strip() else stage_id
    return stage_id, last, time.monotonic() - t0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m anneal_sim.sweep_ray", description=__doc__.splitlines()[0])
    p.add_argument("--plan", required=True, help="the plan as JSON (OUT/plan.json)")
    p.add_argument("--sweep", required=True, help="the sweep file (each task runs `anneal sweep stage` on it)")
    p.add_argument("--anneal", required=True, help="the anneal binary, at the same path on every node")
    p.add_argument("--address", required=True, help="HOST:PORT of the cluster's head, or `local` to start one")
    p.add_argument("--cwd", default=os.getcwd(), help="the sweep's working directory on every node")
    p.add_argument("--retries", type=int, default=3, help="runs of a stage again after its node dies")
    a = p.parse_args(argv)

    try:
        import ray
    except ImportError:
        print(
            "anneal sweep --ray needs Ray in this Python: pip install -e 'python-sim[ray]'",
            file=sys.stderr,
        )
        return 2
    import json

    with open(a.plan) as f:
        plan = json.load(f)
    stages: list[dict[str, Any]] = plan["stages"]
    # The driver's settings the stages need, passed with each task (not as a runtime env, whose
    # workers Ray would have to start anew instead of taking the idle ones it keeps).
    env = {k: v for k, v in os.environ.items() if k in ("ANNEAL_PYTHON", "RUST_LOG", "PATH")}
    if a.address == "local":
        ray.init(log_to_driver=False)
    else:
        ray.init(address=a.address, log_to_driver=False)
    max_cpus = max(int(n["Resources"].get("CPU", 0)) for n in ray.nodes() if n["Alive"])
    print(
        f"sweep {plan['name']}: {len(stages)} stages on Ray ({len([n for n in ray.nodes() if n['Alive']])} nodes)",
        flush=True,
    )

    task = ray.remote(max_retries=a.retries, retry_exceptions=False)(
        lambda sid, *deps: run_stage(a.anneal, a.sweep, a.cwd, sid, env)
    )
    refs: dict[str, Any] = {}
    for st in stages:
        # A stage asks for the CPUs it keeps busy, at most what the largest node has.
        cpus = max(1, min(int(st["cpus"]), max_cpus))
        deps = [refs[d] for d in st["deps"]]
        refs[st["id"]] = task.options(num_cpus=cpus, name=st["id"]).remote(st["id"], *deps)

    pending = list(refs.values())
    done = 0
    while pending:
        ready, pending = ray.wait(pending, num_returns=1)
        try:
            sid, last, seconds = ray.get(ready[0])
        except Exception as e:  # the stage's error (StageFailed) or the cluster's, printed as it came
            for r in pending:
                ray.cancel(r, force=True)
            cause = getattr(e, "cause", None) or e
            print(f"error: {cause}", file=sys.stderr, flush=True)
            ray.shutdown()
            return 1
        done += 1
        print(f"[{done}/{len(stages)}] {last} ({seconds:.1f} s on Ray)", flush=True)
    print(f"sweep {plan['name']}: done; tables in {plan['out']}", flush=True)
    ray.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())

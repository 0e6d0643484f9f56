"""A suite's grid as Ray tasks: one task per independent cell, on any number of machines.

Stages run in the local sweep's order (see asabench/suites.py), each as a set of parallel tasks:

1. train: one task per training cell (all seeds of one config: `runner.train`, one vmapped program);
2. attack: once every training task has finished, one task per attacker group (`train_attackers`);
3. eval: then the evaluation cells, in batches of cells that share programs (`evaluate_cells`).

Each task gets one GPU (`num_gpus=1`) when the cluster has GPUs, else one CPU. Tasks receive the
registry's root path, never a connection, and open their own `Registry`; every write is an SQLite
transaction, so the results directory must be on a filesystem every node sees, with working POSIX
locks (docs/scaling.md).

Retries and idempotence: a task whose worker dies (SIGKILL, OOM, a lost node) is run again, at most
twice (`max_retries=2`). Every stage asks the registry what is done, so a retried task redoes
nothing that was stored: a training cell claims its runs again, which the registry allows because
the dead worker's row is stale (on the same host its pid is gone; on another host its heartbeat
ages past `stale_after`), and resumes from the latest checkpoint; attackers do the same; an
evaluation is stored under an id derived from what it measures, so it is written once. A task that
finds its runs held by a live process (`RunBusyError`: another sweep, or a dead worker on another
host whose heartbeat is still fresh) waits for it and tries again, for up to `stale_after` + 2 min.
"""

from __future__ import annotations

import os
import signal
import socket
import time
from collections import defaultdict
from pathlib import Path

import ray

EVAL_BATCH = 256
"""Evaluation cells per task; cells of one task and attack share compiled programs."""
MAX_RETRIES = 2
BUSY_WAIT_S = 20.0


# -- inside the workers ---------------------------------------------------------------------------

def _setup_worker():
    from asabench.cli import setup_jax

    setup_jax()  # the persistent compilation cache ($ASABENCH_JAX_CACHE), as the CLI does


def _worker_log(label: str, lines: list[str]):
    def log(msg):
        text = str(msg)
        lines.append(text)
        print(f"[{label}] {text}", flush=True)

    return log


def _release_own_claims(registry):
    """Runs this worker process claimed before a later claim of the same group failed.

    A Ray worker runs one task at a time, so every 'running' row under this pid is this task's.
    Left 'running', they would look held by a live process (this worker) to the next attempt.
    """
    host, pid = socket.gethostname(), os.getpid()
    for row in registry.find_runs(status="running"):
        if row["host"] == host and row["pid"] == pid:
            registry.fail_run(row["run_id"], "released: another run of its group was held by a live process")


def _while_busy(registry, fn, log):
    """fn(), retried while a run it needs is held by a live process (until that could go stale)."""
    from asabench.registry import RunBusyError

    deadline = time.time() + registry.stale_after + 120.0
    while True:
        try:
            return fn()
        except RunBusyError as e:
            _release_own_claims(registry)
            if time.time() > deadline:
                raise
            log(f"busy: {e}; trying again in {BUSY_WAIT_S:.0f} s")
            time.sleep(BUSY_WAIT_S)


def _kill_after_checkpoint(marker: str | None, registry, run_ids):
    """Fault injection for tests: the first task to see a checkpoint of its runs SIGKILLs its worker.

    `marker` is a file path created atomically, so exactly one attempt of one task dies.
    """
    if not marker:
        return
    from asabench import checkpoint

    if not any(checkpoint.complete_checkpoints(registry.run_dir(r)) for r in run_ids):
        return
    try:
        fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return
    os.write(fd, f"{socket.gethostname()} {os.getpid()}\n".encode())
    os.close(fd)
    os.kill(os.getpid(), signal.SIGKILL)


def train_cell(root: str, cfg, seeds: list[int], label: str, kill_marker: str | None = None) -> dict:
    """One training cell: every seed of `cfg` (resumes whatever a dead attempt left)."""
    _setup_worker()
    from asabench import runner
    from asabench.registry import Registry

    registry = Registry(root)
    ids = runner.run_ids(cfg, seeds)
    lines: list[str] = []
    base = _worker_log(label, lines)

    def log(msg):
        base(msg)
        _kill_after_checkpoint(kill_marker, registry, ids)

    t0 = time.time()
    out = _while_busy(registry, lambda: runner.train(cfg, list(seeds), registry, resume=True, progress=False,
                                                     log=log), log)
    return {"ids": out, "seconds": time.time() - t0, "pid": os.getpid(), "host": socket.gethostname(),
            "resumed": any(s.startswith("resuming") for s in lines)}


def attack_group(root: str, victims: list[str], kind: str, eta: float, kappa: float, steps, overrides,
                 label: str) -> dict:
    """One attacker group: a fresh attacker per victim seed."""
    _setup_worker()
    from asabench.attacks.learned import train_attackers
    from asabench.registry import Registry
    from asabench.suites import _all_completed

    registry = Registry(root)
    log = _worker_log(label, [])
    if not _all_completed(registry, victims):
        log("victims not trained yet, skipped")
        return {"ids": [], "skipped": True}
    t0 = time.time()
    ids = _while_busy(registry, lambda: train_attackers(registry, victims, kind, eta, kappa, steps, overrides,
                                                        progress=False, log=log), log)
    return {"ids": ids, "seconds": time.time() - t0, "pid": os.getpid(), "host": socket.gethostname()}


def evaluate_batch(root: str, cells: list, label: str) -> dict:
    """A batch of evaluation cells (those already stored are skipped)."""
    _setup_worker()
    from asabench.evaluation import evaluate_cells
    from asabench.registry import Registry

    registry = Registry(root)
    log = _worker_log(label, [])
    t0 = time.time()
    mjx = [c for c in cells if c.backend == "mjx"]
    dmc = [c for c in cells if c.backend == "dm_control"]
    ids = evaluate_cells(registry, mjx, log=log) if mjx else []
    if dmc:
        from asabench.dmc_backend import evaluate_dmc_cells

        ids += evaluate_dmc_cells(registry, dmc, log=log)
    return {"ids": ids, "seconds": time.time() - t0, "pid": os.getpid(), "host": socket.gethostname()}


_remote = {f.__name__: ray.remote(max_retries=MAX_RETRIES, retry_exceptions=False)(f)
           for f in (train_cell, attack_group, evaluate_batch)}


# -- on the driver --------------------------------------------------------------------------------

def _one_line(e: BaseException) -> str:
    cause = getattr(e, "cause", None) or e
    text = str(cause).strip()
    return (text.splitlines()[0] if text else type(cause).__name__)[:300]


def _plain(log):
    """Text that came from tasks (labels, error messages) for `log`: escaped for a rich Console."""
    try:
        from rich.console import Console
        from rich.markup import escape
    except ImportError:
        return str
    return escape if isinstance(getattr(log, "__self__", None), Console) else str


def _run_stage(name: str, jobs: list[tuple[str, object]], log) -> dict:
    """Wait for every (label, object ref); -> {tasks, done, failed, results}."""
    safe = _plain(log)
    pending = {ref: label for label, ref in jobs}
    done, failed, results = 0, [], []
    t0 = time.time()
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        for ref in ready:
            label = pending.pop(ref)
            try:
                out = ray.get(ref)
            except Exception as e:  # RayTaskError (the task raised), WorkerCrashedError (retries spent), ...
                failed.append(label)
                log(f"  {name} failed: {safe(label)}: {safe(_one_line(e))}")
                continue
            done += 1
            results.append(out)
            extra = f" in {out['seconds']:.0f}s" if "seconds" in out else ""
            log(f"  {name} done ({done + len(failed)}/{len(jobs)}): {safe(label)}{extra}")
    return {"tasks": len(jobs), "done": done, "failed": len(failed), "failed_labels": failed,
            "results": results, "seconds": time.time() - t0}


def _start_ray(address, num_cpus, log) -> bool:
    """Connect to (or start) Ray; True when this call did, so the sweep shuts it down after."""
    if ray.is_initialized():
        return False
    address = address or os.environ.get("RAY_ADDRESS") or None
    if address:
        ray.init(address=address, log_to_driver=True)
        log(f"ray: connected to the cluster at {address}")
    else:
        ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=True)
        log("ray: started a local instance (set RAY_ADDRESS or pass address= to use a cluster)")
    return True


def _options(num_gpus_per_task):
    if num_gpus_per_task is None:
        num_gpus_per_task = 1 if ray.cluster_resources().get("GPU", 0) > 0 else 0
    if not num_gpus_per_task:
        return {"num_cpus": 1}
    opts = {"num_gpus": num_gpus_per_task}
    if num_gpus_per_task < 1:
        # JAX preallocates 75% of a GPU per process; tasks sharing a GPU must each take their share.
        fraction = f"{0.9 * num_gpus_per_task:.3f}"
        opts["runtime_env"] = {"env_vars": {"XLA_PYTHON_CLIENT_MEM_FRACTION": fraction}}
    return opts


def _eval_batches(cells, task_of: dict[str, str]) -> list[tuple[str, list]]:
    groups: dict[tuple, list] = defaultdict(list)
    for c in cells:
        groups[(task_of.get(c.run_id, "?"), c.attack, c.backend)].append(c)
    out = []
    for (task, attack, backend), members in sorted(groups.items()):
        for i in range(0, len(members), EVAL_BATCH):
            part = members[i:i + EVAL_BATCH]
            out.append((f"eval {task} {attack}" + ("" if backend == "mjx" else f" ({backend})")
                        + f" [{i + 1}-{i + len(part)} of {len(members)}]", part))
    return out


def ray_sweep(suite, registry, *, dry_run: bool = False, only: str | None = None, log=print,
              address: str | None = None, num_gpus_per_task: float | None = None, num_cpus: int | None = None,
              _fault_marker: str | None = None) -> dict:
    """Fill what `suite` needs that `registry` lacks, each independent cell as a Ray task.

    `address`: a Ray cluster ("auto", "ray://host:10001", ...); default $RAY_ADDRESS, else a local
    instance with `num_cpus` CPUs (default: all) and the local GPUs. `num_gpus_per_task`: default 1
    when the cluster has GPUs, else tasks take one CPU. Returns the summary per stage.
    `_fault_marker` (tests only): a file path; the first training task to checkpoint creates it and
    SIGKILLs its own worker (see `_kill_after_checkpoint`).
    """
    from asabench import runner
    from asabench.registry import group_of
    from asabench.suites import (_all_completed, _attackers_done, _steps, attacker_jobs, attacker_steps, eval_cells,
                                 expected_attackers, protagonist_steps, protagonists)

    root = str(Path(registry.root).expanduser().resolve())
    prot = protagonists(suite)
    train_todo = [c for c in prot.cells if not _all_completed(registry, runner.run_ids(c[4], suite.seeds))]
    jobs = attacker_jobs(suite, prot)
    attackers = expected_attackers(suite, prot)
    attack_todo = [j for j in jobs if not _attackers_done(registry, *j, attackers)]
    cells, waiting = eval_cells(suite, prot, registry, attackers)
    eval_todo = [c for c in cells if not registry.has_evaluation(c.spec())]
    train_steps = protagonist_steps(suite, registry, train_todo)
    attack_steps = attacker_steps(suite, prot, attack_todo, registry, attackers)
    summary = {"train": {"cells": len(prot.cells), "todo": len(train_todo), "steps_todo": train_steps},
               "attack": {"groups": len(jobs), "todo": len(attack_todo), "steps_todo": attack_steps},
               "eval": {"cells": len(cells), "todo": len(eval_todo), "waiting": waiting}}
    log(f"[bold]{suite.name}[/bold] (ray): train {len(prot.cells) - len(train_todo)}/{len(prot.cells)} cells done "
        f"({len(suite.seeds)} seeds each; {_steps(train_steps)} env steps left to train); "
        f"attack {len(jobs) - len(attack_todo)}/{len(jobs)} groups done ({_steps(attack_steps)} env steps left to train); "
        f"eval {len(cells) - len(eval_todo)}/{len(cells)} cells done, {waiting} more waiting for protagonists or attackers")
    if dry_run:
        return summary

    started = _start_ray(address, num_cpus, log)
    try:
        opts = _options(num_gpus_per_task)
        res = ray.cluster_resources()
        per_task = f"{opts['num_gpus']:g} GPU" if "num_gpus" in opts else "1 CPU"
        log(f"ray: {res.get('GPU', 0):g} GPU(s), {res.get('CPU', 0):g} CPU(s) in the cluster; each task takes {per_task}")
        stats = {}
        if only in (None, "train"):
            refs = []
            for t, m, e, k, cfg in train_todo:
                label = f"train {t} {m} eta={e:g} kappa={k:g}"
                refs.append((label, _remote["train_cell"].options(**opts).remote(
                    root, cfg, list(suite.seeds), label, _fault_marker)))
            log(f"train: {len(refs)} task(s)")
            stats["train"] = _run_stage("train", refs, log)

        if only in (None, "attack"):
            attack_todo = [j for j in jobs if not _attackers_done(registry, *j, attackers)]
            refs, skipped = [], 0
            for ids, kind, eta, kappa in attack_todo:
                label = f"attack {kind} eta={eta:g} kappa={kappa:g} vs {group_of(ids[0])}"
                if not _all_completed(registry, ids):
                    skipped += 1
                    log(f"  {_plain(log)(label)}: victims not trained yet, skipped")
                    continue
                refs.append((label, _remote["attack_group"].options(**opts).remote(
                    root, ids, kind, eta, kappa, suite.attack_steps, suite.attack_train, label)))
            log(f"attack: {len(refs)} task(s)" + (f", {skipped} skipped (victims not trained)" if skipped else ""))
            stats["attack"] = _run_stage("attack", refs, log)
            stats["attack"]["skipped"] = skipped

        if only in (None, "eval"):
            cells, waiting = eval_cells(suite, prot, registry, attackers)
            missing = [c for c in cells if not registry.has_evaluation(c.spec())]
            task_of = {rid: t for t, _, _, _, cfg in prot.cells for rid in runner.run_ids(cfg, suite.seeds)}
            refs = [(label, _remote["evaluate_batch"].options(**opts).remote(root, part, label))
                    for label, part in _eval_batches(missing, task_of)]
            log(f"eval: {len(refs)} task(s) for {len(missing)} cell(s)")
            stats["eval"] = _run_stage("eval", refs, log)
    finally:
        if started:
            ray.shutdown()

    prot_done = sum(_all_completed(registry, runner.run_ids(c[4], suite.seeds)) for c in prot.cells)
    att_done = sum(_attackers_done(registry, *j, attackers) for j in jobs)
    cells, waiting = eval_cells(suite, prot, registry, attackers)
    ev_done = sum(registry.has_evaluation(c.spec()) for c in cells)
    for stage, st in stats.items():
        summary[stage].update(tasks=st["tasks"], done=st["done"], failed=st["failed"],
                              failed_tasks=st["failed_labels"], seconds=round(st["seconds"], 1),
                              results=st["results"])
    summary["train"]["completed"] = prot_done
    summary["attack"]["completed"] = att_done
    summary["eval"].update(completed=ev_done, cells=len(cells), waiting=waiting)
    per_stage = "; ".join(f"{s}: {st['done']}/{st['tasks']} tasks done, {st['failed']} failed"
                          for s, st in stats.items())
    log(f"[bold]summary[/bold] (ray): {per_stage or 'nothing run'}. Registry: train {prot_done}/{len(prot.cells)}, "
        f"attackers {att_done}/{len(jobs)}, evaluations {ev_done}/{len(cells)} (+{waiting} waiting)")
    return summary

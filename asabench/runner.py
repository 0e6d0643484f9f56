"""Drives a Trainer for a group of seeds: registry rows, checkpoints, resume, curves, NaN guard.

The compiled iteration runs all seeds at once; this loop only fetches each iteration's metrics
(a handful of scalars per seed) to drive the progress bar and the divergence check.
"""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass
from pathlib import Path
import jax
import jax.numpy as jnp
import numpy as np

from asabench import checkpoint, interrupt, precision, provenance, sharding
from asabench.config import TrainConfig
from asabench.registry import ATTACK_METRICS, CURVE_KINDS, Registry, make_run_id
from asabench.trainer import ADVERSARY, PROTAGONIST, Trainer, make_train


class TrainingDiverged(RuntimeError):
    """NaN/inf in a seed's losses or parameters; the message names the seeds and the iteration."""


class RunStoppedError(RuntimeError):
    """A run was stopped earlier and needs --resume or --force."""


# Stored with status 'failed'; registry.is_paused reads the first word (as for the two messages below).
PAUSED = "paused at a checkpoint; continue with --resume"
INTERRUPTED = "stopped: interrupted; `train --resume`, or its `attack` or `sweep` command rerun, carries on from its last checkpoint"
# Seconds between heartbeats when checkpoints are further apart, well inside Registry.stale_after.
HEARTBEAT_EVERY_S = 60.0


@dataclass
class SeedRun:
    seed: int
    run_id: str
    claim: str
    parent: str | None = None


def run_kind(cfg: TrainConfig) -> str:
    return "attack" if cfg.frozen_protagonist else "train"


def run_ids(cfg: TrainConfig, seeds) -> list[str]:
    return [make_run_id(run_kind(cfg), cfg.to_dict(), int(s)) for s in seeds]


def description(cfg: TrainConfig, trainer: Trainer, run: SeedRun, iteration: int) -> dict:
    seed, run_id = run.seed, run.run_id
    return {
        "run_id": run_id, "kind": run_kind(cfg), "seed": int(seed), "iteration": int(iteration),
        "env_steps": int(iteration) * cfg.env_steps_per_iteration,
        "task": cfg.env, "method": cfg.method, "eta": cfg.eta, "kappa": cfg.kappa,
        "adversary": trainer.adversary.kind, "obs_size": trainer.env.obs_size,
        "action_size": trainer.env.action_size, "config": cfg.to_dict(), "config_hash": cfg.hash(),
        "code_version": provenance.code_version(), "parent": run.parent,
    }


def eval_iterations(cfg: TrainConfig) -> set[int]:
    if cfg.num_evals <= 0:
        return set()
    return {int(round(x)) for x in np.linspace(0, cfg.num_iterations, cfg.num_evals + 1)}


def _stack(states):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *states)


def _seed_slice(state, i):
    return jax.tree_util.tree_map(lambda x: x[i], state)


def _eval_keys(seeds, iteration):
    return jnp.stack([jax.random.fold_in(jax.random.PRNGKey(10_000 + int(s)), iteration) for s in seeds])


class Progress:
    """The rich progress bar: one seed's steps and steps/s (excluding the compiling first iteration), return."""

    def __init__(self, label: str, total_steps: int, start_steps: int, enabled: bool = True):
        self.enabled = enabled
        self.total = total_steps
        self._rate_start: tuple[float, int] | None = None
        self._last: tuple[float, int] | None = None
        if not enabled:
            return
        from rich.console import Console
        from rich.progress import BarColumn, Progress as RichProgress, TextColumn, TimeElapsedColumn

        console = Console()
        if not console.is_terminal:  # a log keeps the final line whole: steps/s and the return last
            console = Console(width=200)
        self.bar = RichProgress(
            TextColumn("[bold]{task.description}"), BarColumn(),
            TextColumn("{task.completed:,.0f}/{task.total:,.0f} steps"),
            TextColumn("{task.fields[rate]}"), TextColumn("return {task.fields[ret]}"),
            TimeElapsedColumn(), transient=False, console=console)
        self.bar.start()
        self.task = self.bar.add_task(label, total=total_steps, completed=start_steps, rate="compiling", ret="-")

    def rate(self, seeds: int) -> float | None:
        """Aggregate env steps/s since the first (compiling) iteration, or None."""
        if self._rate_start is None or self._last is None or self._last[1] == self._rate_start[1]:
            return None
        (t0, s0), (t1, s1) = self._rate_start, self._last
        return seeds * (s1 - s0) / max(t1 - t0, 1e-9)

    def update(self, steps: int, ret: float, eval_ret: float | None = None):
        now = time.time()
        if self._rate_start is None:
            self._rate_start = (now, steps)
        self._last = (now, steps)
        if not self.enabled:
            return
        if self._last == self._rate_start:
            rate = "…"
        else:
            t0, s0 = self._rate_start
            rate = f"{(steps - s0) / max(now - t0, 1e-9):,.0f} steps/s per seed"  # the counter is one seed's too
        text = "-" if not np.isfinite(ret) else f"{ret:.1f}"
        if eval_ret is not None:
            text += f" (eval {eval_ret:.1f})"
        self.bar.update(self.task, completed=steps, rate=rate, ret=text)

    def close(self):
        if self.enabled:
            self.bar.stop()


def _claim(registry: Registry, cfg: TrainConfig, seed: int, run_id: str, victims, force: bool) -> str:
    return registry.claim_run(
        run_id, kind=run_kind(cfg), task=cfg.env, method=cfg.method, eta=cfg.eta, kappa=cfg.kappa,
        seed=int(seed), config=cfg.to_dict(), code_version=provenance.code_version(),
        packages=provenance.package_versions(), device=provenance.device_description(),
        num_timesteps=cfg.num_iterations * cfg.env_steps_per_iteration,
        parent=(victims or {}).get(int(seed)), force=force)


def _reset_attackers_of(registry: Registry, victim: str) -> None:
    """A retrained protagonist is a new policy: attackers trained against the old one keep their
    ids (an attacker's config names its victim's config, not its weights), so they are reset to
    train again from scratch, and every evaluation that used them goes."""
    for attacker in registry.find_runs(kind="attack", parent=victim):
        if registry.reset_run(attacker["run_id"], f"its victim {victim} was retrained; this attacker trains again"):
            shutil.rmtree(registry.run_dir(attacker["run_id"]) / "checkpoints", ignore_errors=True)


def _stopped_at_a_checkpoint(registry: Registry, run_id: str) -> str | None:
    """The shown status of a stored run that stopped part-way and can resume, else None."""
    from asabench.registry import RunNotFoundError

    try:
        row = registry.get_run(run_id)
    except RunNotFoundError:
        return None
    if row["run_id"] != run_id:  # a prefix match ("...-s1" of "...-s10") is another run
        return None
    status = registry.shown_status(row)
    if status in ("stale", "failed", "paused") and checkpoint.latest(registry.run_dir(run_id)) is not None:
        return status
    return None


def claim_seeds(registry: Registry, cfg: TrainConfig, seeds, *, resume: bool, force: bool,
                victims: dict[int, str] | None = None, busy: dict[int, str] | None = None) -> list[SeedRun]:
    """Claim every seed this process can; `busy` collects {seed: why} for those another live
    process holds (RunBusyError if that is every seed)."""
    busy = {} if busy is None else busy
    if not (resume or force):
        # Refuse before claiming: a claim records who ran it and overwrites the row's status, and
        # a refused command should leave a stale or paused run reading as it did.
        for run_id in run_ids(cfg, seeds):
            status = _stopped_at_a_checkpoint(registry, run_id)
            if status is not None:
                raise RunStoppedError(f"run {run_id} was stopped part-way ({status}); pass --resume to continue it "
                                      "or --force to restart it")
    from asabench.registry import RunBusyError

    runs: list[SeedRun] = []
    for seed, run_id in zip(seeds, run_ids(cfg, seeds)):
        try:
            claim = _claim(registry, cfg, seed, run_id, victims, force)
        except RunBusyError as e:
            # Another process trains this seed: leave it to that process and train the others, so
            # overlapping seed groups (0-1 beside 1-2) still train every seed (issue 44).
            busy[int(seed)] = str(e)
            continue
        except BaseException:
            for r in runs:  # release the seeds this call already holds, so a retry is not blocked
                if r.claim != "completed":
                    registry.fail_run(r.run_id, "not started: another seed of the group could not be claimed")
            raise
        run_dir = registry.run_dir(run_id)
        if claim == "new" and force and (run_dir / "checkpoints").exists():
            shutil.rmtree(run_dir / "checkpoints")
        if claim == "new" and force and not victims:
            _reset_attackers_of(registry, run_id)
        if claim == "resume" and not resume and checkpoint.latest(run_dir) is not None:
            registry.fail_run(run_id, "stopped; waiting for --resume")
            for r in runs:
                if r.claim != "completed":  # a completed seed stays completed
                    registry.fail_run(r.run_id, "not started: another seed of the group needs --resume")
            raise RunStoppedError(f"run {run_id} was stopped part-way; pass --resume to continue it or --force to restart it")
        runs.append(SeedRun(int(seed), run_id, claim, (victims or {}).get(int(seed))))
    if busy and not runs:
        raise RunBusyError(next(iter(busy.values())) if len(busy) == 1 else
                           f"every seed is being trained by another process: {'; '.join(busy.values())}")
    return runs


def train(cfg: TrainConfig, seeds, registry: Registry, *, resume: bool = False, force: bool = False,
          progress: bool = True, victims: dict[int, str] | None = None, time_limit_s: float | None = None,
          max_iterations: int | None = None, log=print, on_claimed=None) -> list[str]:
    """Train (or continue) one run per seed, all seeds in one vmapped program. Returns run ids.

    `on_claimed()` is called once the seeds are claimed, before anything is trained (the CLI's banner).

    `victims` maps each seed to the run id of its frozen protagonist (attacker training; the
    config's `frozen_protagonist` then names the victims' config hash).
    `time_limit_s` / `max_iterations` pause the runs cleanly at a checkpoint (status 'failed' with
    a 'paused' message, resumable), so a long run can span several short sessions.
    """
    if bool(victims) != bool(cfg.frozen_protagonist):
        raise ValueError("victims and cfg.frozen_protagonist go together")
    busy: dict[int, str] = {}
    runs = claim_seeds(registry, cfg, seeds, resume=resume, force=force, victims=victims, busy=busy)
    if on_claimed is not None:
        on_claimed()
    for seed, why in busy.items():
        log(f"seed {seed} is left to the process that holds it: {why}")
    todo = [r for r in runs if r.claim != "completed"]
    for r in runs:
        if r.claim == "completed":
            run_dir = registry.run_dir(r.run_id)
            gone = ""
            if checkpoint.latest(run_dir) is None:
                gone = "; its checkpoints are not here, so it cannot be evaluated or attacked"
            elif checkpoint.final_is_missing(run_dir, cfg.num_iterations):
                gone = (f"; its final checkpoint (iteration {cfg.num_iterations}) is not here, so it cannot be "
                        "evaluated or attacked until it is retrained (--force)")
            log(f"{r.run_id}: already completed, reusing (pass --force to retrain){gone}")
    if not todo:
        _raise_busy(busy, runs)
        return [r.run_id for r in runs]
    try:
        victim_policy = None if not victims else (lambda seed: load_policy(registry, victims[seed])[1])
        _train_group(cfg, todo, registry, progress=progress, victim_policy=victim_policy, log=log,
                     deadline=None if time_limit_s is None else time.time() + time_limit_s,
                     max_iterations=max_iterations)
    except BaseException as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        if isinstance(e, KeyboardInterrupt):  # resumable, and `ls` shows it as paused
            msg = INTERRUPTED
        for r in todo:
            try:
                if registry.get_run(r.run_id)["status"] == "running":
                    registry.fail_run(r.run_id, msg[:500])
            except Exception:  # the registry itself may be what failed
                pass
        raise
    _raise_busy(busy, runs)
    return [r.run_id for r in runs]


def _raise_busy(busy: dict[int, str], runs: list[SeedRun]) -> None:
    """After the free seeds are stored: a non-zero exit that names the seeds another process holds,
    so a script does not go on to evaluate them before that process has finished."""
    if busy:
        from asabench.registry import RunBusyError

        done = ",".join(str(r.seed) for r in runs) or "none"
        raise RunBusyError(f"seeds {','.join(map(str, sorted(busy)))} are being trained by another process "
                           f"({'; '.join(busy.values())}); this command trained or found seeds {done}; "
                           "wait for that process, then rerun")


def _shared_iteration(found: list[list[Path]]) -> int | None:
    """The newest iteration every list of complete checkpoints holds; None if some list is empty."""
    if not found or not all(found):
        return None
    shared = set.intersection(*({int(p.name) for p in f} for f in found))
    return max(shared) if shared else None


def resume_iteration(registry: Registry, run_ids: list[str]) -> int:
    """The iteration `train` resumes these seeds from together: their newest shared checkpoint, else 0."""
    return _shared_iteration([checkpoint.complete_checkpoints(registry.run_dir(r)) for r in run_ids]) or 0


def _initial_state(trainer: Trainer, todo: list[SeedRun], registry: Registry, victim_policy):
    """Fresh or restored per-seed states, stacked; all seeds restart from a common iteration."""
    latest = {r.run_id: checkpoint.complete_checkpoints(registry.run_dir(r.run_id)) for r in todo}
    common = _shared_iteration(list(latest.values()))
    if common is not None:
        template = jax.eval_shape(trainer.init, jax.random.PRNGKey(0))  # tracing init costs seconds: only here
        states = [checkpoint.restore_state(registry.run_dir(r.run_id) / "checkpoints" / f"{common:08d}", template)
                  for r in todo]
        return _stack(states), common
    if any(latest.values()):
        # Starting the group afresh would overwrite the progress that some seeds have stored.
        where = ", ".join(f"seed {r.seed}: " + (",".join(str(int(p.name)) for p in latest[r.run_id]) or "none")
                          for r in todo)
        raise RunStoppedError(f"seeds {','.join(str(r.seed) for r in todo)} share no checkpoint to resume from "
                              f"together (iterations {where}); train them in separate commands (--seeds), or pass "
                              "--force to restart them all")
    state = trainer.init_seeds(jnp.stack([jax.random.PRNGKey(r.seed) for r in todo]))
    if victim_policy is not None:
        victims = _stack([victim_policy(r.seed)["protagonist"] for r in todo])
        state = state.replace(protagonist=state.protagonist.replace(params=victims["params"], stats=victims["stats"]))
    return state, 0


def _train_group(cfg: TrainConfig, todo: list[SeedRun], registry: Registry, **kwargs):
    # Scoped, not process-wide: a later evaluation in this process must not inherit it by accident
    # (each path sets its own, precision.scoped), and jit keys its caches on the scope.
    # A stop request is acted on only where the loop polls for it (interrupt.check, every
    # iteration): raised inside JAX's tracing or compiling it crashed the process at exit.
    with precision.scoped(cfg.matmul_precision), interrupt.deferred():
        return _train_group_scoped(cfg, todo, registry, **kwargs)


def _train_group_scoped(cfg: TrainConfig, todo: list[SeedRun], registry: Registry, *, progress: bool, victim_policy,
                        log, deadline: float | None = None, max_iterations: int | None = None):
    trainer = make_train(cfg)
    seeds = [r.seed for r in todo]
    state, start = _initial_state(trainer, todo, registry, victim_policy)
    for r in todo:  # all seeds restart from the iteration they share, maybe before a seed's own steps
        registry.restart_segment(r.run_id, start * cfg.env_steps_per_iteration, seeds)
    state = sharding.place(state)  # every visible device: environments split, gradients all-reduced
    if len(jax.devices()) > 1:
        log(sharding.describe(state))
    per_iter = cfg.env_steps_per_iteration
    # An attacker's protagonist is frozen: its clean return is the victim's, measured already.
    evals = set() if cfg.frozen_protagonist else eval_iterations(cfg)
    diverged = {r.run_id: 0 for r in todo}
    lost: dict[str, str] = {}  # run id -> why: seeds whose parameters went non-finite
    label = f"{cfg.env} {cfg.method}" + (f" eta={cfg.eta:g} kappa={cfg.kappa:g}" if cfg.eta or cfg.kappa else "")
    label += f" seeds {','.join(map(str, seeds))}"
    if start:
        log(f"resuming {len(todo)} run(s) from iteration {start}/{cfg.num_iterations}")
    bar = Progress(label, cfg.num_iterations * per_iter, start * per_iter, enabled=progress)
    pending: dict[str, dict[str, list[tuple[int, float]]]] = {r.run_id: {} for r in todo}
    last_eval = None
    paused_at = None
    beat = time.time()
    try:
        for it in range(start, cfg.num_iterations):
            interrupt.check()
            if it > start and ((deadline is not None and time.time() > deadline)
                               or (max_iterations is not None and it - start >= max_iterations)):
                if (it % cfg.checkpoint_every) != 0:
                    _checkpoint(cfg, trainer, state, todo, registry, it, pending, lost)
                paused_at = it
                break
            if it in evals:
                last_eval = _evaluate(trainer, state, todo, registry, seeds, it, per_iter, lost)
            state, metrics = trainer.iterate(state, trainer.phase(it))
            m = jax.device_get(metrics)
            for i in np.flatnonzero(~np.asarray(m["finite"])):
                # Seeds are independent programs in one vmap: the others train on. This one's state
                # is NaN from here, so it is neither checkpointed nor recorded again.
                r = todo[i]
                if r.run_id not in lost:
                    # A resume restores the checkpoint's random key too, so it replays the same
                    # batches: say what would change the outcome.
                    lost[r.run_id] = f"diverged: non-finite loss or parameter at iteration {it + 1}; " \
                                     "the last good checkpoint is kept (a --resume replays the same random keys, " \
                                     "so it would likely diverge again; a lower learning_rate or max_grad_norm, " \
                                     "or another seed, is a new run)"
                    registry.fail_run(r.run_id, lost[r.run_id])
                    log(f"{r.run_id}: {lost[r.run_id]}")
            if len(lost) == len(todo):
                raise TrainingDiverged("every seed diverged: " + "; ".join(f"{run} {why}" for run, why in lost.items()))
            live = np.array([r.run_id not in lost for r in todo])
            steps = (it + 1) * per_iter
            learned = _learned(trainer, it)
            for i, r in enumerate(todo):
                if not live[i]:
                    continue
                if m["episodes"][i] > 0:  # train_return carries the last value through iterations with none
                    pending[r.run_id].setdefault("train", []).append((steps, float(m["train_return"][i])))
                if m["diverged"][i] > 0:
                    pending[r.run_id].setdefault("diverged", []).append((steps, float(m["diverged"][i])))
                    diverged[r.run_id] += int(m["diverged"][i])
                for kind in CURVE_KINDS:
                    if kind in m and kind.split("/")[0] in learned:
                        pending[r.run_id].setdefault(kind, []).append((steps, float(m[kind][i])))
                for kind in ATTACK_METRICS:
                    budget = cfg.kappa if kind.startswith("attack/obs_") else cfg.eta
                    if budget > 0:  # with no budget of that kind, the adversary's output does nothing
                        pending[r.run_id].setdefault(kind, []).append((steps, float(m[kind][i])))
            done = it + 1 == cfg.num_iterations
            if done and cfg.num_iterations in evals:  # before the bar's last update, which shows it
                last_eval = _evaluate(trainer, state, todo, registry, seeds, it + 1, per_iter, lost)
            train_return = _mean_finite(m["train_return"][live])
            bar.update(steps, train_return, last_eval)
            if time.time() - beat > HEARTBEAT_EVERY_S:  # another host's claim reads a silent run as dead
                for r in todo:
                    if r.run_id not in lost:
                        registry.touch(r.run_id)
                beat = time.time()
            if done or (it + 1) % cfg.checkpoint_every == 0:
                _checkpoint(cfg, trainer, state, todo, registry, it + 1, pending, lost)
                if not progress:
                    rate = bar.rate(len(todo))
                    log(f"  iteration {it + 1}/{cfg.num_iterations}: train return {train_return:.1f}"
                        + (f", eval {last_eval:.1f}" if last_eval is not None else "")
                        + (f", {rate:,.0f} env steps/s over all seeds" if rate else ""))
    finally:
        bar.close()
    rate = bar.rate(len(todo))  # every seed was computed, the lost ones too
    survivors = [r for r in todo if r.run_id not in lost]
    if paused_at is not None:
        for r in survivors:
            registry.fail_run(r.run_id, PAUSED)
        log(f"paused {len(survivors)} run(s) at iteration {paused_at}/{cfg.num_iterations}; continue with --resume")
        _raise_lost(lost)
        return
    if any(diverged.values()):
        log("training episodes ended by a diverged simulation (curve `diverged`): "
            + ", ".join(f"{run} {n}" for run, n in diverged.items() if n))
    for r in survivors:
        registry.complete_run(r.run_id, cfg.num_iterations * per_iter)
    if cfg.frozen_protagonist:  # an attacker: the frozen victim's clean return says nothing of the attack
        last = _mean_finite(m["train_return"][live]) if cfg.num_iterations > start else float("nan")
        result = (f"; the victim's return under it {last:.1f} in the last training episodes "
                  "(mean over seeds; `asabench eval` measures it)" if np.isfinite(last) else "")
    else:
        result = f"; final clean eval return {last_eval:.1f} (mean over seeds)" if last_eval is not None else ""
    log(f"completed {len(survivors)} run(s): {', '.join(r.run_id for r in survivors)}"
        + (f"; {rate:,.0f} env steps/s over all seeds after the first iteration" if rate else "") + result)
    _raise_lost(lost)


def _mean_finite(values) -> float:
    values = np.asarray(values, dtype=float)
    return float(values[np.isfinite(values)].mean()) if np.any(np.isfinite(values)) else float("nan")


def _raise_lost(lost: dict[str, str]):
    """After the other seeds are stored: a non-zero exit that names the seeds that diverged."""
    if lost:
        raise TrainingDiverged(f"{len(lost)} seed(s) diverged, the others are stored: "
                               + "; ".join(f"{run} {why}" for run, why in lost.items()))


def _learned(trainer: Trainer, iteration: int) -> set[str]:
    """The players whose update ran at this iteration: only their diagnostics mean anything
    (the other player's are zeros from the skipped branch)."""
    phase = trainer.phase(iteration)
    out = set()
    if trainer.protagonist_learns and (not trainer.adversary_learns or phase == PROTAGONIST):
        out.add("protagonist")
    if trainer.adversary_learns and (not trainer.protagonist_learns or phase == ADVERSARY):
        out.add("adversary")
    return out


def _evaluate(trainer, state, todo, registry, seeds, it, per_iter, lost) -> float:
    """Every live seed's clean return, stored as its `eval` point; -> their mean."""
    returns = np.asarray(jax.device_get(trainer.evaluate(state, _eval_keys(seeds, it))))
    means = []
    for i, r in enumerate(todo):
        if r.run_id not in lost:
            means.append(float(returns[i].mean()))
            registry.add_curve(r.run_id, "eval", [(it * per_iter, means[-1])])
    return float(np.mean(means))


def _checkpoint(cfg, trainer, state, todo, registry, iteration, pending, lost):
    host = jax.device_get(state)
    with interrupt.deferred():  # a stop waits for every seed's checkpoint and its registry rows
        for i, r in enumerate(todo):
            if r.run_id in lost:  # its last good checkpoint stays the latest
                continue
            checkpoint.save(registry.run_dir(r.run_id), iteration, _seed_slice(host, i),
                            description(cfg, trainer, r, iteration))
            for kind, points in pending[r.run_id].items():
                registry.add_curve(r.run_id, kind, points)
            pending[r.run_id] = {}
            registry.heartbeat(r.run_id, iteration * cfg.env_steps_per_iteration)


def load_policy(registry: Registry, run_id: str):
    """(config, trainer-free policy dict, description) of a run's latest checkpoint."""
    from asabench import config as config_mod
    from asabench.networks import Adversary, Protagonist
    from asabench.normalizer import init_stats
    from asabench.methods import get_method

    run = registry.get_run(run_id)
    path = checkpoint.latest(registry.run_dir(run["run_id"]))
    if path is None:
        raise checkpoint.CheckpointError(f"run {run['run_id']} has no complete checkpoint in {registry.run_dir(run['run_id'])}")
    try:
        desc = checkpoint.read_description(path)
    except checkpoint.CheckpointError as e:
        raise _for_completed(e, run) from None
    cfg = config_mod.from_dict(desc["config"])
    at = desc.get("iteration")
    if run["status"] == "completed" and at is not None and int(at) < cfg.num_iterations:
        # The final checkpoint was removed (by hand, or on the advice for a corrupt one): an older
        # policy would be evaluated or attacked under the completed run's name.
        raise checkpoint.CheckpointError(
            f"run {run['run_id']} completed at iteration {cfg.num_iterations}, but its latest checkpoint is "
            f"iteration {int(at)}: its final policy is gone, and an earlier one would stand in for it; retrain the "
            f"run ({retrain_command(run)})")
    d_s, d_a = desc["obs_size"], desc["action_size"]
    prot = Protagonist(d_s, d_a, cfg.policy_hidden_layer_sizes, cfg.value_hidden_layer_sizes)
    adv = Adversary(get_method(cfg.method).adversary, d_s, d_a, cfg.adversary_hidden_layer_sizes,
                    cfg.value_hidden_layer_sizes)
    key = jax.random.PRNGKey(0)
    stats = jax.eval_shape(lambda: init_stats(d_s))
    template = {"protagonist": {"params": jax.eval_shape(prot.init, key), "stats": stats},
                "adversary": {"params": jax.eval_shape(adv.init, key), "stats": stats}}
    players = checkpoint.policy_players(desc)
    try:
        policy = checkpoint.restore_policy(path, {k: template[k] for k in players})
    except checkpoint.CheckpointError as e:
        raise _for_completed(e, run) from None
    return cfg, policy, desc


def _for_completed(error: checkpoint.CheckpointError, run: dict) -> checkpoint.CheckpointError:
    """A corrupt latest checkpoint of a completed run is its final policy: removing it (the advice
    for a run still training) would leave an earlier policy that `load_policy` refuses to stand in."""
    head, sep, _ = str(error).rpartition("; remove ")
    if run["status"] != "completed" or not sep:
        return error
    return checkpoint.CheckpointError(f"{head}; it holds completed run {run['run_id']}'s final policy, so retrain "
                                      f"the run ({retrain_command(run)})")


def retrain_command(run: dict) -> str:
    """What retrains a run from scratch: a protagonist's `train`, an attacker's `attack`."""
    return "attack --force" if run.get("kind") == "attack" else "train --force"


"""Suites: a TOML file describes a whole experiment; `sweep` fills what the registry lacks.

Stages run in dependency order: train (protagonists) -> attack (fresh attackers against frozen
protagonists) -> eval (every grid). Each stage asks the registry what is done, so a sweep can be
stopped at any point and rerun to carry on. See suites/paper.toml for every key, documented.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from asabench import config as config_mod
from asabench import checkpoint, grids, runner, tasks
from asabench.attacks import ATTACKS, AttackError, get_attack
from asabench.config import ConfigError
from asabench.evaluation import EvalCell, evaluate_cells
from asabench.methods import get_method
from asabench.registry import RunBusyError, RunNotFoundError, group_of

STAGES = ("train", "attack", "eval")
PAPER_TABLE_BUDGET = {"PendulumSwingup": 0.05, "FingerSpin": 0.05, "CheetahRun": 0.10}
METHOD_MODES = ("clean", "table", "budgets")


class SuiteError(ConfigError):
    """A malformed suite file; one line."""


@dataclass(frozen=True)
class Suite:
    name: str
    description: str
    tasks: tuple[str, ...]
    seeds: tuple[int, ...]
    budgets: tuple[float, ...]
    table_budget: dict[str, float]
    methods: dict[str, str]
    train: dict[str, Any]
    train_by_task: dict[str, dict[str, Any]]
    episodes: int = 20
    mass_scales: tuple[float, ...] = ()
    damping_scales: tuple[float, ...] = ()
    attack_steps: int | None = None
    attack_train: dict[str, Any] = field(default_factory=dict)
    table_attacks: tuple[str, ...] = ()
    fig6_attacks: tuple[str, ...] = ()
    fig5: bool = False
    cotrained: bool = True
    whitebox: tuple[str, ...] = ()
    dm_control: bool = False


_TOP = {"train", *config_mod.SUITE_SECTIONS}


def _check_keys(table: dict, allowed: set, where: str):
    for k in table:
        if k not in allowed:
            raise SuiteError(f"unknown key '{k}' in [{where}]; valid keys: {', '.join(sorted(allowed))}")


def _list(table: dict, key: str, where: str, default=()) -> list:
    """A list value: a bare string would otherwise be read one character at a time."""
    value = table.get(key, default)
    if not isinstance(value, (list, tuple)):
        raise SuiteError(f"[{where}] {key} must be a list, e.g. {key} = [...] (got {value!r})")
    return list(value)


def _numbers(table: dict, key: str, where: str, default=()) -> tuple[float, ...]:
    values = _list(table, key, where, default)
    try:
        if any(isinstance(v, bool) for v in values):  # float(True) is 1.0
            raise TypeError
        return tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise SuiteError(f"[{where}] {key} must be a list of numbers (got {values!r})") from None


def load_suite(path: str | Path) -> Suite:
    p = Path(path)
    shipped = sorted(f.stem for f in Path("suites").glob("*.toml"))  # those of the checkout it runs in
    where = f"; suites live in suites/ ({', '.join(shipped)})" if shipped else "; suites live in the checkout's suites/"
    raw = config_mod.read_toml(p, "suite file", where, SuiteError)
    try:
        return _parse_suite(p, raw)
    except (ConfigError, AttackError):
        raise
    except (TypeError, ValueError) as e:  # a number given as text, a list where a table goes, ...
        raise SuiteError(f"suite file '{p}' has a value of the wrong type: {e}") from None


def _parse_suite(p: Path, raw: dict) -> Suite:
    _check_keys(raw, _TOP, "top level")
    s = raw.get("suite", {})
    _check_keys(s, {"name", "description", "tasks", "seeds", "budgets", "table_budget"}, "suite")
    names = tuple(_list(s, "tasks", "suite", list(PAPER_TABLE_BUDGET)))
    twice = sorted({t for t in names if names.count(t) > 1})
    if twice:  # the plan would count (and the sweep visit) its cells twice
        raise SuiteError(f"[suite] tasks names {', '.join(map(str, twice))} more than once")
    if not names:
        raise SuiteError(f"suite file '{p}' names no tasks: [suite] tasks = [...]; valid: {', '.join(tasks.available_tasks())}")
    for t in names:
        tasks.check_task(t)
    given = s.get("table_budget", {})
    if not isinstance(given, dict):
        raise SuiteError(f"[suite] table_budget must be a table of task = budget, e.g. table_budget = "
                         f"{{ {names[0]} = 0.05 }} (got {given!r})")
    stray = [k for k in given if k not in names]
    if stray:  # a misspelt task would leave the real one at the paper's default, unremarked
        raise SuiteError(f"[suite] table_budget names {', '.join(stray)}, not a task of this suite; its tasks: "
                         f"{', '.join(names)}")
    for k, v in given.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise SuiteError(f"[suite] table_budget of {k} must be a number (got {v!r})")
    table_budget = {**PAPER_TABLE_BUDGET, **{k: float(v) for k, v in given.items()}}
    for t in names:
        if t not in table_budget:
            raise SuiteError(f"task '{t}' needs a table budget: [suite] table_budget = {{ {t} = 0.05 }}")
        if not 0 < table_budget[t] <= 1:  # every attack of Tables 3-5 is evaluated at it
            raise SuiteError(f"[suite] table_budget of {t} must lie in (0, 1] (got {table_budget[t]:g})")
    methods = dict(raw.get("methods", {}))
    if not methods:
        raise SuiteError(f"suite file '{p}' names no methods: add a [methods] table, e.g. ppo = \"clean\", asa = \"table\"")
    for m, mode in methods.items():
        get_method(m)
        if mode not in METHOD_MODES:
            raise SuiteError(f"method '{m}' has mode '{mode}'; valid modes: {', '.join(METHOD_MODES)}")
    train = dict(raw.get("train", {}))
    by_task = {k: train.pop(k) for k in list(train) if isinstance(train[k], dict)}
    for t in by_task:
        if t not in names:
            raise SuiteError(f"[train.{t}] names no task of this suite; its tasks: {', '.join(names)}")
    for k in list(train) + [k for d in by_task.values() for k in d]:
        if k not in config_mod.FIELD_NAMES or k in ("env", "method", "eta", "kappa"):
            raise config_mod.unknown_key_error(k) if k not in config_mod.FIELD_NAMES else SuiteError(
                f"[train] cannot set '{k}': the suite sets it per cell")
    a = raw.get("attack", {})
    _check_keys(a, {"steps", "kinds", "fig6", "fig5", "train"}, "attack")
    e = raw.get("eval", {})
    _check_keys(e, {"episodes", "mass_scales", "damping_scales", "cotrained", "whitebox", "dm_control"}, "eval")
    for key, table, where, families in (("kinds", a, "attack", ("learned",)),
                                        ("fig6", a, "attack", ("random", "learned", "whitebox")),
                                        ("whitebox", e, "eval", ("whitebox",))):
        # Each list feeds one stage (kinds: attackers to train; fig6: attacks on PPO, which has no
        # co-trained adversary), and a misfit would fail only when that stage came, hours later.
        for kind in _list(table, key, where):
            if not isinstance(kind, str):
                raise SuiteError(f"[{where}] {key} must be a list of attack names (got {kind!r})")
            if get_attack(kind).family not in families:
                valid = [n for n, k in ATTACKS.items() if k.family in families]
                raise SuiteError(f"[{where}] {key} cannot name '{kind}' ({get_attack(kind).family}); valid: "
                                 f"{', '.join(valid)}")
    if not isinstance(a.get("train", {}), dict):
        raise SuiteError(f"[attack] train must be a table of config keys, e.g. [attack.train] with "
                         f"num_envs = 64 (got {a['train']!r})")
    budgets = _numbers(s, "budgets", "suite", grids.PAPER_BUDGETS)
    for where, table, key in (("attack", a, "steps"), ("eval", e, "episodes")):
        if key in table and (isinstance(table[key], bool) or not isinstance(table[key], (int, float))):
            raise SuiteError(f"[{where}] {key} must be a number (got {table[key]!r})")
        if key in table and not (math.isfinite(table[key]) and table[key] == int(table[key])):
            raise SuiteError(f"[{where}] {key} must be a whole number (got {table[key]!r})")  # int() would cut it
    if any(not (0 < b <= 1) for b in budgets):
        raise SuiteError(f"[suite] budgets must lie in (0, 1]: {budgets}")
    for where, table, keys in (("attack", a, ("fig5",)), ("eval", e, ("cotrained", "dm_control"))):
        for k in keys:  # bool("no") is True
            if k in table and not isinstance(table[k], bool):
                raise SuiteError(f"[{where}] {k} must be true or false (got {table[k]!r})")
    suite = Suite(
        name=s.get("name", p.stem), description=s.get("description", ""), tasks=names,
        seeds=tuple(config_mod.parse_seeds(str(s.get("seeds", "0-4")))), budgets=budgets,
        table_budget=table_budget, methods=methods, train=train, train_by_task=by_task,
        episodes=int(e.get("episodes", 20)), mass_scales=_numbers(e, "mass_scales", "eval"),
        damping_scales=_numbers(e, "damping_scales", "eval"),
        attack_steps=None if "steps" not in a else int(float(a["steps"])), attack_train=dict(a.get("train", {})),
        table_attacks=tuple(a.get("kinds", ())), fig6_attacks=tuple(a.get("fig6", ())), fig5=bool(a.get("fig5", False)),
        cotrained=bool(e.get("cotrained", True)), whitebox=tuple(e.get("whitebox", ())),
        dm_control=bool(e.get("dm_control", False)))
    _check_stages(suite)
    return suite


def _check_stages(suite: Suite) -> None:
    """Resolve every stage's settings now, so that a dry run (or the first stage of a long sweep)
    rejects a value that only the attack or eval stage would otherwise read, hours later."""
    from asabench.evaluation import check_cell

    if suite.attack_steps is not None and suite.attack_steps <= 0:
        raise SuiteError(f"[attack] steps must be positive (got {suite.attack_steps})")
    for t in suite.tasks:
        victim = None
        for m in suite.methods:
            for eta, kappa in method_budgets(suite, t, m):
                victim = train_config(suite, t, m, eta, kappa)
        b = suite.table_budget[t]
        _attacker_config(suite, victim, "hybrid", b, b)
    if suite.episodes <= 0:
        raise SuiteError(f"[eval] episodes must be positive (got {suite.episodes})")
    for m in suite.mass_scales or (1.0,):
        for d in suite.damping_scales or (1.0,):
            try:
                check_cell(EvalCell("-", "none", mass_scale=float(m), damping_scale=float(d), episodes=suite.episodes))
            except AttackError as e:
                raise SuiteError(f"[eval] mass_scales / damping_scales: {e}") from None


# -- the plan ------------------------------------------------------------------------------------

def table_pair(method: str, tb: float) -> tuple[float, float]:
    """A method's training budget at the paper's table budget (eta = kappa = tb where it applies)."""
    m = get_method(method)
    return (tb if m.perturbs_action else 0.0, tb if m.perturbs_observation else 0.0)


def method_budgets(suite: Suite, task: str, method: str) -> list[tuple[float, float]]:
    mode, tb = suite.methods[method], suite.table_budget[task]
    if mode == "clean":
        return [(0.0, 0.0)]
    if mode == "table":
        return [table_pair(method, tb)]
    return sorted({table_pair(method, b) for b in set(suite.budgets) | {tb}})


def train_config(suite: Suite, task: str, method: str, eta: float, kappa: float):
    values = {**suite.train, **suite.train_by_task.get(task, {}), "env": task, "method": method,
              "eta": eta, "kappa": kappa}
    return config_mod.resolve(values)


@dataclass
class Protagonists:
    """The suite's training cells and their run ids."""

    cells: list[tuple[str, str, float, float, object]]  # task, method, eta, kappa, cfg

    def ids(self, suite: Suite, task=None, method=None, eta=None, kappa=None) -> list[str]:
        out = []
        for t, m, e, k, cfg in self.cells:
            if (task in (None, t)) and (method in (None, m)) and (eta is None or abs(e - eta) < 1e-9) \
                    and (kappa is None or abs(k - kappa) < 1e-9):
                out += runner.run_ids(cfg, suite.seeds)
        return out


def protagonists(suite: Suite) -> Protagonists:
    cells = []
    for task in suite.tasks:
        for method in suite.methods:
            for eta, kappa in method_budgets(suite, task, method):
                cells.append((task, method, eta, kappa, train_config(suite, task, method, eta, kappa)))
    return Protagonists(cells)


def at_table_budget(suite: Suite, task: str, method: str, eta: float, kappa: float) -> bool:
    return (eta, kappa) == table_pair(method, suite.table_budget[task])


def table_kinds_for(suite: Suite, method: str) -> tuple[str, ...]:
    """Fresh attackers a table-budget protagonist needs: the hybrid attackers for every method
    (Tables 3-4), single-type attackers for the hybrid methods only (Table 5)."""
    single = method in ("nhybrid", "asa")
    return tuple(k for k in suite.table_attacks if get_attack(k).target == "hybrid" or single)


def attacker_jobs(suite: Suite, prot: Protagonists) -> list[tuple[list[str], str, float, float]]:
    """(victim run ids, attack kind, eta, kappa) for every fresh attacker the suite needs."""
    jobs: dict[tuple, list[str]] = {}

    def add(ids, kind, b):
        eta, kappa = grids.budget_pair(kind, "asa", b)
        jobs.setdefault((kind, eta, kappa, tuple(ids)), list(ids))

    for task, method, eta, kappa, cfg in prot.cells:
        ids = runner.run_ids(cfg, suite.seeds)
        tb = suite.table_budget[task]
        if at_table_budget(suite, task, method, eta, kappa):
            for kind in table_kinds_for(suite, method):
                add(ids, kind, tb)
        if method == "ppo":
            for kind in suite.fig6_attacks:
                if get_attack(kind).family == "learned":
                    for b in suite.budgets:
                        add(ids, kind, b)
        if suite.fig5 and method in ("nr", "atla"):
            # One fresh cross-type attacker per evaluated budget: an attacker trained at 0.05 and
            # evaluated at 0.25 never learned to use the larger budget (issue 42).
            for b in suite.budgets:
                add(ids, "obs" if method == "nr" else "action", b)
    return [(ids, kind, eta, kappa) for (kind, eta, kappa, _), ids in jobs.items()]


def _steps(n: int) -> str:
    """3.53e10 or 2.62e6, as RL papers write step counts; under 1000, whole."""
    mantissa, _, exponent = f"{n:.3g}".partition("e")
    return f"{mantissa}e{int(exponent)}" if exponent else str(n)


def steps_left(registry, cfg, run_ids) -> int:
    """Env steps these seeds of one cell still train for, as `runner.train` would run them:
    completed seeds are skipped and the others resume together from their newest shared
    checkpoint. One joint rollout per iteration serves both players; the periodic evaluations'
    episodes are not counted."""
    open_ids = [r for r in run_ids if not _all_completed(registry, [r])]
    if not open_ids:
        return 0
    left = cfg.num_iterations - runner.resume_iteration(registry, open_ids)
    return len(open_ids) * max(0, left) * cfg.env_steps_per_iteration


def protagonist_steps(suite: Suite, registry, cells) -> int:
    """`steps_left` summed over protagonist cells (Protagonists.cells entries). With
    `attacker_steps`, what a dry run prints, so that a card's steps/s turns a plan into hours
    (benchmarks/README.md does so for one H100)."""
    return sum(steps_left(registry, cfg, runner.run_ids(cfg, suite.seeds)) for *_, cfg in cells)


def attacker_steps(suite: Suite, prot: Protagonists, jobs, registry, attackers: dict[tuple, str]) -> int:
    """`steps_left` summed over the attacker groups `jobs` (attacker_jobs entries); `attackers`:
    expected_attackers(suite, prot)."""
    victim_cfgs = _victim_configs(suite, prot)
    return sum(steps_left(registry, _attacker_config(suite, victim_cfgs[ids[0]], kind, eta, kappa),
                          [attackers[(v, kind, eta, kappa)] for v in ids])
               for ids, kind, eta, kappa in jobs)


def _victim_configs(suite: Suite, prot: Protagonists) -> dict:
    """Protagonist run id -> its config."""
    return {rid: cfg for *_, cfg in prot.cells for rid in runner.run_ids(cfg, suite.seeds)}


def _attacker_config(suite: Suite, victim_cfg, kind: str, eta: float, kappa: float):
    """The config this suite trains an attacker of `kind` under, against `victim_cfg`'s runs."""
    from asabench.attacks.learned import attacker_config

    return attacker_config(victim_cfg, kind, eta, kappa, suite.attack_steps, suite.attack_train)


def expected_attackers(suite: Suite, prot: Protagonists) -> dict[tuple, str]:
    """(victim run id, attack kind, eta, kappa) -> the attacker run id this suite trains for it.

    The id hashes the attacker's whole config, [attack] steps and train included: an attacker of
    the same kind and budget trained under other settings is not this suite's, and a changed
    `steps` trains new attackers instead of reusing the old ones unremarked.
    """
    victim_cfgs = _victim_configs(suite, prot)
    out = {}
    for ids, kind, eta, kappa in attacker_jobs(suite, prot):
        cfg = _attacker_config(suite, victim_cfgs[ids[0]], kind, eta, kappa)
        out.update({(v, kind, eta, kappa): a for v, a in zip(ids, runner.run_ids(cfg, suite.seeds))})
    return out


def eval_cells(suite: Suite, prot: Protagonists, registry,
               attackers: dict[tuple, str] | None = None) -> tuple[list[EvalCell], int]:
    """Every evaluation cell whose inputs exist, and how many more cells still wait for their
    protagonist or attacker to be trained (so a dry run before training counts the whole plan).
    `attackers`: expected_attackers(suite, prot), when the caller has it already."""
    cells, pending = [], set()  # pending: cells a missing protagonist or attacker still blocks
    n = suite.episodes
    ready = False
    attackers = expected_attackers(suite, prot) if attackers is None else attackers

    def add(*new):
        (cells.extend if ready else pending.update)(new)

    def learned(run_id, kind, eta, kappa):
        who = attackers.get((run_id, kind, eta, kappa)) if ready else None
        if who is not None and not _all_completed(registry, [who]):
            who = None
        if who is None:
            pending.add((run_id, kind, eta, kappa))
        else:
            cells.append(EvalCell(run_id, kind, eta, kappa, who, episodes=n))

    for task, method, eta, kappa, cfg in prot.cells:
        tb = suite.table_budget[task]
        table = at_table_budget(suite, task, method, eta, kappa)
        for run_id in runner.run_ids(cfg, suite.seeds):
            ready = _all_completed(registry, [run_id])
            if table:
                add(EvalCell(run_id, "none", episodes=n))
                add(*(EvalCell(run_id, "none", mass_scale=float(m), episodes=n) for m in suite.mass_scales if m != 1))
                add(*(EvalCell(run_id, "none", damping_scale=float(d), episodes=n) for d in suite.damping_scales if d != 1))
                for kind in table_kinds_for(suite, method):
                    e, k = grids.budget_pair(kind, method, tb)
                    learned(run_id, kind, e, k)
                for kind in suite.whitebox:
                    e, k = grids.budget_pair(kind, method, tb)
                    add(EvalCell(run_id, kind, e, k, episodes=n))
                if suite.dm_control:
                    add(EvalCell(run_id, "none", episodes=n, backend="dm_control"))
            if method in ("nr", "atla") and suite.cotrained:
                for b in suite.budgets:
                    e, k = grids.budget_pair("co-trained", method, b)
                    add(EvalCell(run_id, "co-trained", e, k, episodes=n))
            if method in ("nr", "atla") and suite.fig5:
                other = "obs" if method == "nr" else "action"
                for b in suite.budgets:
                    e, k = grids.budget_pair(other, method, b)
                    learned(run_id, other, e, k)  # the attacker of that budget
            if method == "ppo":
                for kind in suite.fig6_attacks:
                    for b in suite.budgets:
                        e, k = grids.budget_pair(kind, method, b)
                        if get_attack(kind).family == "learned":
                            learned(run_id, kind, e, k)
                        else:
                            add(EvalCell(run_id, kind, e, k, episodes=n))
    unique = list({c: None for c in cells})
    return unique, len(pending)


def runs_still_needed(suite: Suite, registry) -> set[str]:
    """Run ids whose checkpoints the suite's remaining work will load: protagonists not completed,
    victims of attackers not trained yet, and the run and attacker of every evaluation cell not
    stored yet. A completed run outside this set is needed again only to re-evaluate it."""
    prot = protagonists(suite)
    need = {r for *_, cfg in prot.cells for r in runner.run_ids(cfg, suite.seeds) if not _all_completed(registry, [r])}
    attackers = expected_attackers(suite, prot)
    for ids, kind, eta, kappa in attacker_jobs(suite, prot):
        if not _attackers_done(registry, ids, kind, eta, kappa, attackers):
            need.update(ids)
    cells, _ = eval_cells(suite, prot, registry, attackers)
    for c in cells:
        if not registry.has_evaluation(c.spec()):
            need.update(r for r in (c.run_id, c.attacker) if r)
    return need


# -- the sweep -----------------------------------------------------------------------------------

LAUNCHERS = ("local", "ray")


def check_launcher(launcher: str) -> None:
    if launcher not in LAUNCHERS:
        raise SuiteError(f"unknown launcher '{launcher}'; valid launchers: {', '.join(LAUNCHERS)}")


def sweep(suite: Suite, registry, *, dry_run=False, only=None, progress=True, launcher="local",
          time_limit_s=None, log=print) -> dict:
    check_launcher(launcher)
    if launcher == "ray":
        from asabench.launch import ray_sweep

        return ray_sweep(suite, registry, dry_run=dry_run, only=only, log=log)
    deadline = None if time_limit_s is None else time.time() + time_limit_s
    prot = protagonists(suite)
    summary = {}
    left = lambda: None if deadline is None else max(1.0, deadline - time.time())  # noqa: E731
    out_of_time = lambda: deadline is not None and time.time() > deadline  # noqa: E731

    # Cells another process holds are skipped, not waited for (waiting would idle this worker);
    # the summary says so, and a rerun after that process ends picks them up.
    busy = 0
    diverged: list[str] = []  # cells with a seed that diverged: their other seeds are stored

    # Stage 1: protagonists.
    todo = [(t, m, e, k, cfg) for t, m, e, k, cfg in prot.cells if not _all_completed(registry, runner.run_ids(cfg, suite.seeds))]
    train_steps = protagonist_steps(suite, registry, todo)
    log(f"[bold]{suite.name}[/bold]: train {len(prot.cells) - len(todo)}/{len(prot.cells)} cells done "
        f"({len(suite.seeds)} seeds each); {_steps(train_steps)} env steps left to train")
    summary["train"] = {"cells": len(prot.cells), "todo": len(todo), "steps_todo": train_steps}
    if not dry_run and only in (None, "train"):
        for t, m, e, k, cfg in todo:
            if out_of_time():
                break
            log(f"train {t} {m} eta={e:g} kappa={k:g}")
            try:
                runner.train(cfg, list(suite.seeds), registry, resume=True, progress=progress, log=log,
                             time_limit_s=left())
            except RunBusyError as err:  # another sweep on this registry holds it: take the next cell
                log(f"  skipped, held by another process ({err})")
                busy += 1
            except runner.TrainingDiverged as err:
                log(f"  {err}")
                diverged.append(f"train {t} {m}")

    # Stage 2: attackers.
    jobs = attacker_jobs(suite, prot)
    attackers = expected_attackers(suite, prot)
    pending = [j for j in jobs if not _attackers_done(registry, *j, attackers)]
    attack_steps = attacker_steps(suite, prot, pending, registry, attackers)
    log(f"attack: {len(jobs) - len(pending)}/{len(jobs)} attacker groups done; "
        f"{_steps(attack_steps)} env steps left to train")
    summary["attack"] = {"groups": len(jobs), "todo": len(pending), "steps_todo": attack_steps}
    if not dry_run and only in (None, "attack"):
        from asabench.attacks.learned import train_attackers

        for ids, kind, eta, kappa in pending:
            if out_of_time():
                break
            if not _all_completed(registry, ids):
                log(f"attack {kind} eta={eta:g} kappa={kappa:g}: victims not trained yet, skipped")
                continue
            log(f"attack {kind} eta={eta:g} kappa={kappa:g} against {group_of(ids[0])} ({len(ids)} seeds)")
            try:
                train_attackers(registry, ids, kind, eta, kappa, suite.attack_steps, suite.attack_train,
                                progress=progress, log=log, time_limit_s=left())
            except RunBusyError as err:
                log(f"  skipped, held by another process ({err})")
                busy += 1
            except runner.TrainingDiverged as err:
                log(f"  {err}")
                diverged.append(f"attack {kind} eta={eta:g} kappa={kappa:g}")

    # Stage 3: evaluations.
    cells, waiting = eval_cells(suite, prot, registry, attackers)
    missing = [c for c in cells if not registry.has_evaluation(c.spec())]
    log(f"eval: {len(cells) - len(missing)}/{len(cells)} cells done, {waiting} more waiting for protagonists or attackers")
    summary["eval"] = {"cells": len(cells), "todo": len(missing), "waiting": waiting}
    if not dry_run and only in (None, "eval") and not out_of_time():
        # A run whose weights were left behind (tools/pack_registry.py sheds those nothing in the
        # suite needed then) cannot be evaluated here; one such cell must not stop all the others.
        unloadable = sorted({r for c in missing for r in (c.run_id, c.attacker) if r and not _has_policy(registry, r)})
        if unloadable:
            log(f"eval: skipped the cells of {len(unloadable)} run(s) with no checkpoint here (weights not "
                f"carried?): {', '.join(unloadable)}")
            missing = [c for c in missing if not {c.run_id, c.attacker} & set(unloadable)]
        mjx = [c for c in missing if c.backend == "mjx"]
        evaluate_cells(registry, mjx, log=log)
        dmc = [c for c in missing if c.backend == "dm_control"]
        if dmc:
            from asabench.dmc_backend import evaluate_dmc_cells

            evaluate_dmc_cells(registry, dmc, log=log)
    if not dry_run:
        log(f"[bold]summary[/bold]: {describe_progress(progress_of(suite, registry, prot, jobs, attackers))}"
            + (f"; {busy} cell(s) skipped while another process held them, rerun once it is done" if busy else "")
            + (f"; a seed diverged in {len(diverged)} cell(s) ({', '.join(diverged)}): `asabench ls` names it"
               if diverged else "")
            + ("; stopped at the time limit, rerun to carry on" if out_of_time() else ""))
    return summary


def progress_of(suite: Suite, registry, prot: Protagonists | None = None, jobs=None, attackers=None) -> dict:
    """How much of the suite the registry holds: (done, total) of its protagonist groups, attacker
    groups and evaluation cells, and the cells still waiting for a run or an attacker. `prot`,
    `jobs` and `attackers` are computed here unless the caller (the sweep) has them already."""
    prot = prot or protagonists(suite)
    jobs = attacker_jobs(suite, prot) if jobs is None else jobs
    attackers = expected_attackers(suite, prot) if attackers is None else attackers
    cells, waiting = eval_cells(suite, prot, registry, attackers)
    return {"train": (sum(_all_completed(registry, runner.run_ids(c[4], suite.seeds)) for c in prot.cells),
                      len(prot.cells)),
            "attackers": (sum(_attackers_done(registry, *j, attackers) for j in jobs), len(jobs)),
            "evaluations": (sum(registry.has_evaluation(c.spec()) for c in cells), len(cells)),
            "waiting": waiting}


def describe_progress(p: dict) -> str:
    (t, nt), (a, na), (e, ne) = p["train"], p["attackers"], p["evaluations"]
    return f"train {t}/{nt}, attackers {a}/{na}, evaluations {e}/{ne} (+{p['waiting']} waiting)"


def _has_policy(registry, run_id: str) -> bool:
    # eval_cells names runs by their stored ids, so no lookup is needed to find the folder
    return checkpoint.latest(registry.run_dir(run_id)) is not None


def _all_completed(registry, ids) -> bool:
    for run_id in ids:
        try:
            if registry.get_run(run_id)["status"] != "completed":
                return False
        except RunNotFoundError:
            return False
    return True


def _attackers_done(registry, ids, kind, eta, kappa, attackers: dict[tuple, str]) -> bool:
    return _all_completed(registry, [attackers[(v, kind, eta, kappa)] for v in ids])

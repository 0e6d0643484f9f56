"""The `asabench` command line: parses, validates, delegates. No logic of its own."""

from __future__ import annotations

import functools
import os
import sys
from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console
from rich.markup import escape

from asabench import interrupt


def _flags_take_no_value() -> None:
    # typer 0.29's help labels every flag "<bool>", which reads as if it took a value; but
    # `--dry-run true` is a usage error. A flag's row shows no type, as click's own help does.
    try:
        from typer.core import TyperOption
    except ImportError:  # pragma: no cover - another typer layout: its help stays as it is
        return
    shown = getattr(TyperOption, "display_type_rich", None)
    if shown is None or getattr(shown, "_flags_bare", False):
        return

    def display_type_rich(self, ctx):
        return None if getattr(self, "is_flag", False) else shown(self, ctx)

    display_type_rich._flags_bare = True
    TyperOption.display_type_rich = display_type_rich


_flags_take_no_value()

app = typer.Typer(
    help="Adversarially robust RL benchmarks: ASA-PPO and its baselines on MuJoCo Playground (MJX).",
    epilog="""[bold]Examples[/bold]

  asabench tasks                                   (tasks and methods)

  asabench sweep suites/smoke.toml                 (train, attack and evaluate a whole suite)

  asabench report --results results/reference/quick-h200 --suite results/reference/quick-h200/suite.toml --out /tmp/quick-report
  (the shipped reference, with its suite's title and protocol)

  asabench train --env PendulumSwingup --method asa --eta 0.05 --kappa 0.05 --seeds 0-2
""",
    no_args_is_help=True, pretty_exceptions_enable=False, rich_markup_mode="rich", add_completion=False)
console = Console()
if not console.is_terminal:  # a log file or a pipe: whole lines, not cut and wrapped at 80 columns
    console = Console(soft_wrap=True)
err = Console(stderr=True)

RESULTS_HELP = "Results registry directory (default: $ASABENCH_RESULTS or ./results)."


def _print_version(value: bool):
    if value:
        from asabench import __version__
        from asabench.provenance import code_version

        console.print(f"asabench {__version__} (code {code_version()})", highlight=False)
        raise typer.Exit()


@app.callback()
def _root(version: bool = typer.Option(False, "--version", callback=_print_version, is_eager=True,
                                       help="Print the package and code version (the commit results record) and exit.")):
    pass


def _known_errors():
    from asabench.attacks import AttackError
    from asabench.checkpoint import CheckpointError
    from asabench.config import ConfigError
    from asabench.dmc_backend import DMCError
    from asabench.registry import RegistryError
    from asabench.runner import RunStoppedError, TrainingDiverged

    return (ConfigError, RegistryError, CheckpointError, RunStoppedError, TrainingDiverged, DMCError, AttackError)


def command(fn):
    """Turn known errors into one line on stderr and a non-zero exit, never a traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except KeyboardInterrupt:
            interrupt.clear()
            # Only `train` takes --resume; every other command carries on by being rerun as it was.
            again = "rerun with --resume to continue" if fn.__name__ == "train" else "rerun the same command to continue"
            err.print(f"[red]interrupted[/red]: completed work is in the registry; {again}")
            raise typer.Exit(130)
        except typer.Exit:
            raise
        except _known_errors() as e:
            msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            # escape: messages quote TOML sections and extras ([suite], asabench[ray]) that rich
            # would otherwise swallow as markup
            err.print(f"[red]error:[/red] {escape(msg)}", highlight=False, soft_wrap=True)
            raise typer.Exit(2)

    return wrapper


def setup_jax():
    """JAX's persistent compilation cache (compiles dominate on CPU); `$ASABENCH_JAX_CACHE=off` disables it."""
    import jax

    cache = os.environ.get("ASABENCH_JAX_CACHE", str(Path.home() / ".cache" / "asabench" / "jax"))
    if cache and cache.lower() != "off":
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def _registry_root(results: Optional[Path]) -> Path:
    from asabench.registry import RegistryError, default_root

    root = Path(results or default_root())
    if root.exists() and not root.is_dir():
        raise RegistryError(f"--results {root} is a file; a registry is a directory (holding registry.sqlite)")
    return root


def check_positive(flag: str, value: Optional[float], what: str = "a positive number") -> None:
    """A numeric option that must be positive and finite: NaN passes `<= 0` and inf never ends."""
    import math

    from asabench.config import ConfigError

    if value is not None and not (math.isfinite(value) and value > 0):
        raise ConfigError(f"{flag} must be {what} (got {value:g})")


def registry_for(results: Optional[Path], must_exist: bool = False):
    """The registry at --results. Commands that only read it (or need runs already in it) pass
    must_exist, so that a mistyped path is an error rather than a new, empty registry."""
    from asabench.registry import Registry, RegistryError

    root = _registry_root(results)
    if must_exist and not (root / "registry.sqlite").is_file():
        raise RegistryError(f"no registry at {root} (expected {root / 'registry.sqlite'}); pass --results DIR")
    return Registry(root)


# -- train ---------------------------------------------------------------------------------------

@app.command(epilog="""[bold]Examples[/bold]

  asabench train --env PendulumSwingup --method asa --eta 0.05 --kappa 0.05 --seeds 0-4 --steps 2e8

  asabench train --env CheetahRun --method nr --eta 0.1 --config my_brax.toml --set num_envs=1024

  asabench train --env PendulumSwingup --method ppo --steps 1e6 --set num_envs=64 --set batch_size=64 --resume
""")
@command
def train(
    env: Optional[str] = typer.Option(None, "--env", "--task", help="Playground task, e.g. PendulumSwingup, FingerSpin, CheetahRun "
                                      "\\[default: the --config file's, else PendulumSwingup]."),
    method: Optional[str] = typer.Option(None, help="ppo, na, nr, atla, nhybrid or asa \\[default: the --config file's, else ppo]."),
    eta: Optional[float] = typer.Option(None, help="Action-perturbation budget \\[default: the --config file's, else 0]."),
    kappa: Optional[float] = typer.Option(None, help="Observation-perturbation budget \\[default: the --config file's, else 0]."),
    seeds: str = typer.Option("0", help="Seeds, trained together in one vmapped program: 0-4 or 0,2,5."),
    steps: Optional[float] = typer.Option(None, help="Environment steps (num_timesteps); default from the task."),
    config: Optional[Path] = typer.Option(None, "--config", help="TOML file of config keys (brax names)."),
    set_: Optional[List[str]] = typer.Option(None, "--set", help="Override a config key: --set key=value (repeatable)."),
    results: Optional[Path] = typer.Option(None, help=RESULTS_HELP),
    resume: bool = typer.Option(False, help="Continue a stopped run from its last checkpoint."),
    force: bool = typer.Option(False, help="Retrain even if the run is already completed."),
    progress: bool = typer.Option(True, help="Show the progress bar."),
    time_limit: Optional[float] = typer.Option(None, help="Pause cleanly at a checkpoint after this many minutes; continue later with --resume."),
):
    """Train a protagonist (and its adversary) for one method, task and budget, per seed."""
    from asabench import config as config_mod
    from asabench import runner

    check_positive("--time-limit", time_limit, "a positive number of minutes")
    check_positive("--steps", steps)
    overrides = config_mod.with_options(config_mod.parse_overrides(set_), env=env, method=method, eta=eta,
                                        kappa=kappa, num_timesteps=steps)
    cfg = config_mod.resolve(overrides, file=config)
    seed_list = config_mod.parse_seeds(seeds)
    reg = registry_for(results)
    setup_jax()
    stored = {r["run_id"] for r in reg.find_runs(kind="train", task=cfg.env, method=cfg.method)}

    def announce():  # once the seeds are claimed: a refused claim (busy, stopped) stays one line (issue 44)
        console.print(f"training {cfg.env} / {cfg.method} for {cfg.num_iterations} iterations "
                      f"({cfg.num_iterations * cfg.env_steps_per_iteration:,} env steps), seeds {seed_list}, "
                      f"registry {reg.root}")
        fresh = [r for r in runner.run_ids(cfg, seed_list) if r not in stored]
        if resume and fresh:  # a changed --set or --steps names another config: say so, not start over silently
            console.print(f"--resume: nothing stored for {', '.join(fresh)} (this exact config), so it starts from step 0")

    ids = runner.train(cfg, seed_list, reg, resume=resume, force=force, progress=progress, log=console.print,
                       time_limit_s=None if time_limit is None else 60 * time_limit, on_claimed=announce)
    for run_id in ids:
        console.print(f"  {run_id}  ->  {reg.run_dir(run_id)}")


# -- attacks and evaluation ----------------------------------------------------------------------

@app.command(epilog="""[bold]Examples[/bold]

  asabench attack --victim pendulumswingup-ppo-1a2b3c4d5e-s0 --attack hybrid --eta 0.05 --kappa 0.05 --steps 2e7

  asabench attack --victim pendulumswingup-ppo --attack action --eta 0.1 --steps 1e6 --set num_envs=64
""")
@command
def attack(
    victim: List[str] = typer.Option(..., help="Protagonist run id(s), unique prefixes, or a seed group's shared prefix; repeatable."),
    attack: str = typer.Option(..., "--attack", help="Learned attack: action, obs, naive-hybrid or hybrid."),
    eta: float = typer.Option(0.0, help="Action budget."),
    kappa: float = typer.Option(0.0, help="Observation budget."),
    steps: Optional[float] = typer.Option(None, help="Attacker training steps (default: the victim's)."),
    set_: Optional[List[str]] = typer.Option(None, "--set", help="Override an attacker config key."),
    results: Optional[Path] = typer.Option(None, help=RESULTS_HELP),
    force: bool = typer.Option(False, help="Retrain even if this attacker exists."),
    progress: bool = typer.Option(True, help="Show the progress bar."),
):
    """Train a fresh attacker against frozen protagonist(s); only the adversary learns."""
    from asabench import config as config_mod
    from asabench.attacks import check_budgets
    from asabench.attacks.learned import learned_attack, train_attackers

    check_budgets(learned_attack(attack), eta, kappa)  # bad input first, before the registry is read
    check_positive("--steps", steps)
    overrides = config_mod.parse_overrides(set_)
    reg = registry_for(results, must_exist=True)
    setup_jax()
    ids = train_attackers(reg, list(victim), attack, eta, kappa, None if steps is None else int(steps), overrides,
                          force=force, progress=progress, log=console.print)
    for run_id in ids:
        console.print(f"  attacker {run_id}")


@app.command("eval", epilog="""[bold]Examples[/bold]

  asabench eval --run pendulumswingup-asa-1a2b3c4d5e-s0 --attack hybrid --eta 0.05 --kappa 0.05 --attacker pendulumswingup-asa-77

  asabench eval --run pendulumswingup-ppo --attack random --target obs --kappa 0.1 --episodes 20

  asabench eval --run cheetahrun-nr --attack co-trained   # at the run's own training budget

  asabench eval --run cheetahrun-nr --attack co-trained --eta 0.2 --mass-scale 1.5

  asabench eval --run pendulumswingup-ppo --backend dm_control

  asabench eval --run pendulumswingup-ppo --attack mad-pgd --kappa 0.1 --threat additive

  asabench eval --run pendulumswingup-ppo --attack hybrid --eta 0.05 --kappa 0.05 --attacker-mode mean

  asabench eval --run pendulumswingup-ppo --attack search-hybrid --eta 0.05 --kappa 0.05 --scale cpu
  (optimised against each seed first; the artefact is stored under the run's folder and reused)
""")
@command
def eval_cmd(
    run: List[str] = typer.Option(..., help="Protagonist run id(s), unique prefixes or a seed group's prefix; repeatable."),
    attack: str = typer.Option("none", "--attack", help="none, random, action, obs, naive-hybrid, hybrid, co-trained, mad, critic, mad-hybrid, critic-hybrid, "
                               "mad-pgd, critic-pgd, mad-pgd-hybrid, critic-pgd-hybrid, sarsa-obs, sarsa-hybrid, search-obs, search-action, search-hybrid."),
    target: Optional[str] = typer.Option(None, help="For --attack random: obs, action or hybrid \\[default: hybrid]."),
    eta: Optional[float] = typer.Option(None, help="Action budget (every attack but none needs eta or kappa above 0) "
                                        "\\[default: 0; for co-trained, the run's own training eta]."),
    kappa: Optional[float] = typer.Option(None, help="Observation budget \\[default: 0; for co-trained, the run's own "
                                          "training kappa]."),
    attacker: Optional[str] = typer.Option(None, help="Attacker run for a learned attack (default: the newest completed one of this kind and budget against the run; eval names the others when there are several)."),
    episodes: int = typer.Option(20, help="Episodes, all run in parallel."),
    stochastic: bool = typer.Option(False, help="Sample the protagonist's actions instead of its mean."),
    mass_scale: float = typer.Option(1.0, help="Scale every body's mass (Figure 8)."),
    damping_scale: float = typer.Option(1.0, help="Scale every joint's damping (Figure 8)."),
    backend: str = typer.Option("mjx", help="mjx (the training simulator) or dm_control (C MuJoCo, sim-to-sim)."),
    threat: str = typer.Option("multiplicative", help="Observation threat model: multiplicative (the paper's s (1 + kappa d)) "
                               "or additive (s + kappa sigma d, sigma the victim's observation std)."),
    attacker_mode: str = typer.Option("sample", help="A learned or co-trained attacker samples its policy (sample) or acts "
                                      "with its mean (mean)."),
    scale: str = typer.Option("paper", help="For sarsa-* and search-*: the optimisation budget, paper (GPU-sized), cpu or tiny."),
    results: Optional[Path] = typer.Option(None, help=RESULTS_HELP),
    force: bool = typer.Option(False, help="Re-evaluate even if the registry has this cell (sarsa-*, search-*: optimise again)."),
):
    """Evaluate protagonist run(s) under one attack; the rows go into the registry."""

    from asabench import grids
    from asabench.attacks import ATTACKER_MODES, LEARNED, OPTIMISED, AttackError, check_budgets, get_attack
    from asabench.evaluation import EvalCell, check_cell, evaluate_cells
    from asabench.perturbation import THREAT_MODELS

    kind = get_attack(attack, target)
    if threat not in THREAT_MODELS:
        raise AttackError(f"unknown observation threat model '{threat}'; valid: {', '.join(THREAT_MODELS)}")
    if attacker_mode not in ATTACKER_MODES:
        raise AttackError(f"unknown --attacker-mode '{attacker_mode}'; valid: {', '.join(ATTACKER_MODES)}")
    if attacker_mode == "mean" and kind.family not in ("learned", "co-trained"):
        raise AttackError(f"--attacker-mode mean is for learned and co-trained attackers, not '{kind.name}'")
    if kind.family in OPTIMISED:
        from asabench.portfolio import check_scale

        check_scale(scale)
    co_trained = kind.family == "co-trained"
    # Before the registry is read: a budget typo is not a missing attacker. A co-trained budget
    # left out is the run's own, so only the given ones can be checked yet.
    check_budgets(kind, eta or 0.0, kappa or 0.0, partial=co_trained and (eta is None or kappa is None))
    if backend not in ("mjx", "dm_control"):
        raise AttackError(f"unknown backend '{backend}'; valid backends: mjx, dm_control")
    if attacker is not None and kind.family != "learned":
        raise AttackError(f"--attacker goes only with a learned attack ({', '.join(LEARNED)}), not '{kind.name}'")
    reg = registry_for(results, must_exist=True)
    setup_jax()
    cells = []
    named = None if attacker is None else reg.get_run(attacker, kind="attack")["run_id"]
    for run_id in dict.fromkeys(rid for r in run for rid in reg.resolve_group(r, kind="train")):
        e, k = eta or 0.0, kappa or 0.0
        if co_trained:
            e, k = _co_trained_budgets(reg.get_run(run_id, kind="train"), eta, kappa)
            check_budgets(kind, e, k)
        who = named
        if kind.family == "learned" and who is None:
            found = grids.matching_attackers(reg, run_id, kind.name, e, k)
            if not found:
                raise AttackError(f"no completed '{kind.name}' attacker at eta={e:g} kappa={k:g} against {run_id}; "
                                  "train one with asabench attack")
            who = found[-1]
            if len(found) > 1:  # trained under different attack settings: which one is a choice
                console.print(f"{run_id}: {len(found)} completed '{kind.name}' attackers match; using the newest, "
                              f"{who} (--attacker names another: {', '.join(found[:-1])})", highlight=False)
        cells.append(EvalCell(run_id, kind.name, e, k, who, mass_scale, damping_scale, episodes,
                              not stochastic, backend, threat if k > 0 else "multiplicative", attacker_mode))
    if kind.family in OPTIMISED:  # the per-victim optimisation step, or its stored artefact
        from dataclasses import replace

        from asabench import portfolio as portfolio_mod

        if (mass_scale, damping_scale) != (1.0, 1.0) or backend != "mjx":
            raise AttackError(f"attack '{kind.name}' is optimised in the nominal mjx model; evaluate it there")
        for c in cells:  # every other bad input is refused before minutes of optimising
            check_cell(replace(c, artifact="pending"))
        book = portfolio_mod.Portfolio(scale)
        victims = {v.run_id: v for v in portfolio_mod.load_victims(reg, [c.run_id for c in cells])}
        cells = [replace(c, artifact=portfolio_mod.ensure_artifact(reg, victims[c.run_id], book, c.attack, c.eta,
                                                                   c.kappa, c.threat, force=force, log=console.print))
                 for c in cells]
    stored = {c for c in cells if not force and reg.has_evaluation(c.spec())}
    if backend == "dm_control":
        from asabench.dmc_backend import evaluate_dmc_cells

        ids = evaluate_dmc_cells(reg, cells, force=force, log=console.print)
    else:
        ids = evaluate_cells(reg, cells, force=force, log=console.print)
    for cell, eval_id in zip(cells, ids):
        row = reg.get_evaluation(eval_id)
        dynamics = "" if (mass_scale, damping_scale) == (1.0, 1.0) else f" mass={mass_scale:g} damping={damping_scale:g}"
        console.print(f"{cell.run_id}  {kind.name} eta={cell.eta:g} kappa={cell.kappa:g}{dynamics}: "
                      f"[bold]{row['mean']:.1f} ± {row['std']:.1f}[/bold] over {len(row['returns'])} episodes ({backend})"
                      + (f", {cell.threat} threat" if cell.threat != "multiplicative" else "")
                      + (", attacker's mean action" if cell.attacker_mode == "mean" else "")
                      + (f", attacker {row['attacker']}" if row.get("attacker") else "")
                      + (f", [yellow]{row['diverged']} diverged[/yellow] (returns cut short)" if row.get("diverged") else "")
                      + (" [dim](stored earlier; --force recomputes)[/dim]" if cell in stored else ""))


def _co_trained_budgets(run: dict, eta: float | None, kappa: float | None) -> tuple[float, float]:
    """The budgets a co-trained evaluation of `run` uses: each one not given is the run's own
    training budget, so `--attack co-trained` alone evaluates the game the run was trained in."""
    from asabench.attacks import AttackError
    from asabench.methods import METHODS, get_method

    method = get_method(run["method"])
    if not method.learned:
        learned = ", ".join(m for m, spec in METHODS.items() if spec.learned)
        raise AttackError(f"run {run['run_id']} ({run['method']}) has no learned adversary to use as an attacker; "
                          f"--attack co-trained needs a run of {learned}")
    return (float(run["eta"]) if eta is None else eta, float(run["kappa"]) if kappa is None else kappa)


class _Stages:
    """The robustness command's progress bar: one bar per stage (optimising attacks, evaluating)."""

    def __init__(self, bar):
        self.bar, self.task = bar, None

    def stage(self, description: str, total: int) -> None:
        if self.task is not None:
            self.bar.update(self.task, completed=self.bar.tasks[self.task].total)
        self.task = self.bar.add_task(description, total=max(total, 1), completed=0 if total else 1)

    def advance(self, n: int = 1) -> None:
        if self.task is not None and n:
            self.bar.advance(self.task, n)


@app.command(epilog="""[bold]Examples[/bold]

  asabench robustness --run pendulumswingup-ppo-db932e19c2-s1 --eta 0.05 --kappa 0.05 --scale cpu --results /tmp/quick-h200
  (one seed of the shipped reference, on a CPU: copy results/reference/quick-h200 to /tmp first)

  asabench robustness --run cheetahrun-asa --eta 0.1 --kappa 0.1
  (every seed of a seed group, at the paper-sized optimisation budgets: a GPU's work)

  asabench robustness --run pendulumswingup-nr --eta 0.15 --kappa 0.15 --threat additive --episodes 50
""")
@command
def robustness(
    run: List[str] = typer.Option(..., help="Protagonist run id(s), unique prefixes or a seed group's prefix (every seed); repeatable."),
    eta: float = typer.Option(..., help="Action budget of the portfolio's hybrid budget, in (0, 1]; action members use (eta, 0)."),
    kappa: float = typer.Option(..., help="Observation budget, in (0, 1]; observation members use (0, kappa)."),
    threat: str = typer.Option("multiplicative", help="Observation threat model: multiplicative (the paper's) or additive "
                               "(kappa x the victim's per-feature observation std)."),
    episodes: int = typer.Option(20, help="Evaluation episodes per member and seed (the same start states for every member)."),
    scale: str = typer.Option("paper", help="Optimisation budget of Robust Sarsa and the search: paper (GPU-sized), cpu, or tiny (tests); "
                              "part of the portfolio's hash."),
    results: Optional[Path] = typer.Option(None, help=RESULTS_HELP),
    force: bool = typer.Option(False, help="Optimise and evaluate every member again instead of reusing stored artefacts and rows."),
    progress: bool = typer.Option(True, help="Show the progress bar."),
):
    """Run the fixed attack portfolio against every seed of a protagonist; store and print each seed's worst case.

    Members: uniform noise, every stored learned attacker of the budget (sampling and its mean), the co-trained
    adversary, white-box MAD and critic PGD, Robust Sarsa and a gradient-free search (asabench.portfolio). Each
    member's result is an evaluation row; each seed's verdict (worst member, its mean, CVaR10, every member) goes
    into the registry's robustness table with the portfolio's version and hash."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.table import Table

    from asabench import portfolio as portfolio_mod

    portfolio_mod.check_request(eta, kappa, threat, scale, episodes)  # before the registry is read
    reg = registry_for(results, must_exist=True)
    victims = portfolio_mod.load_victims(reg, list(run))  # every seed's final policy, before any work
    book = portfolio_mod.Portfolio(scale)
    phash = book.hash()
    console.print(f"portfolio v{book.version} {phash[:12]} (scale {scale}, {len(book.members)} members) at "
                  f"eta={eta:g} kappa={kappa:g}, {threat} threat model, {episodes} episodes; registry {reg.root}",
                  highlight=False)
    setup_jax()
    if progress and console.is_terminal:
        bar = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                       console=console, transient=True)
        with bar:
            rows = portfolio_mod.run_portfolio(reg, list(run), eta, kappa, threat=threat, episodes=episodes,
                                               scale=scale, force=force, log=console.print, progress=_Stages(bar),
                                               portfolio=book, victims=victims)
    else:
        rows = portfolio_mod.run_portfolio(reg, list(run), eta, kappa, threat=threat, episodes=episodes, scale=scale,
                                           force=force, log=console.print, portfolio=book, victims=victims)
    wide = console if console.is_terminal else Console(width=max(console.width, 160))
    for row in rows:
        table = Table(title=f"{row['run_id']} (seed {row['seed']}, {row['method']}): portfolio at eta={eta:g} "
                            f"kappa={kappa:g}, {threat}", title_justify="left")
        for col in ("member", "eta", "kappa", "mean ± std", "note"):
            table.add_column(col, no_wrap=col != "note")
        for name, m in row["members"].items():
            if "absent" in m:
                table.add_row(name, "", "", "[dim]absent[/dim]", f"[dim]{escape(m['absent'])}[/dim]")
                continue
            worst = name == row["worst_attack"]
            value = f"{m['mean']:.1f} ± {m['std']:.1f}"
            note = " ".join(x for x in (f"attacker {m['attacker']}" if m.get("attacker") else "",
                                         f"{len(m['others'])} other attacker(s) weaker" if m.get("others") else "",
                                         f"{m['diverged']} diverged" if m.get("diverged") else "") if x)
            table.add_row(f"[bold red]{name}[/bold red]" if worst else name, f"{m['eta']:g}", f"{m['kappa']:g}",
                          f"[bold red]{value} ◀ worst[/bold red]" if worst else value, escape(note))
        wide.print(table)
        absent = sum("absent" in m for m in row["members"].values())
        console.print(f"[bold]{row['run_id']}[/bold]: worst case [bold]{row['worst_mean']:.1f}[/bold] by "
                      f"[bold]{row['worst_attack']}[/bold]; CVaR10 {row['cvar10']:.1f}; "
                      f"{len(row['members']) - absent} members run, {absent} absent", highlight=False)
    if len(rows) > 1:
        import statistics
        from collections import Counter

        worst = [r["worst_mean"] for r in rows]
        most, n = Counter(r["worst_attack"] for r in rows).most_common(1)[0]
        console.print(f"over {len(rows)} seeds: median worst case {statistics.median(worst):.1f} "
                      f"(min {min(worst):.1f}, max {max(worst):.1f}); most often worst: {most} ({n} of {len(rows)})",
                      highlight=False)
    console.print(f"stored {len(rows)} verdict(s) in {reg.root} (table robustness, portfolio {phash[:12]}); "
                  "`asabench report` tabulates them", highlight=False)


@app.command("cross-evaluate", epilog="""[bold]Examples[/bold]

  asabench cross-evaluate --task PendulumSwingup --method nr --attack co-trained --budgets 0.05,0.1,0.15,0.2,0.25

  asabench cross-evaluate --method ppo --attack random-hybrid,action,obs,naive-hybrid,hybrid --train-attackers --attack-steps 1e7

  asabench cross-evaluate --task CheetahRun --attack none --mass-scales 0.25,0.5,1,1.5,2 --dry-run
""")
@command
def cross_evaluate(
    task: Optional[str] = typer.Option(None, help="Only protagonists of this task."),
    method: Optional[str] = typer.Option(None, help="Only this method (comma-separated list allowed)."),
    train_eta: Optional[float] = typer.Option(None, help="Only protagonists trained at this eta."),
    train_kappa: Optional[float] = typer.Option(None, help="Only protagonists trained at this kappa."),
    seeds: Optional[str] = typer.Option(None, help="Only these seeds (0-4 or 0,2)."),
    attack: str = typer.Option("none", "--attack", help="Comma-separated attacks."),
    budgets: str = typer.Option("0.05,0.1,0.15,0.2,0.25", help="Evaluation budgets b: action (b,0), obs (0,b), hybrid (b,b)."),
    mass_scales: Optional[str] = typer.Option(None, help="Clean evaluations at these mass scales."),
    damping_scales: Optional[str] = typer.Option(None, help="Clean evaluations at these damping scales."),
    episodes: int = typer.Option(20, help="Episodes per cell."),
    train_attackers: bool = typer.Option(False, help="Train missing learned attackers first (at each cell's budget)."),
    attack_steps: Optional[float] = typer.Option(None, help="Steps for attackers trained here."),
    dry_run: bool = typer.Option(False, help="Only print the cells, marked done or to run."),
    results: Optional[Path] = typer.Option(None, help=RESULTS_HELP),
):
    """Fill an evaluation grid: protagonists (a filter) x attacks x budgets (Figures 4-6, 8, Tables 3-5)."""
    from rich.table import Table

    from asabench import config as config_mod
    from asabench import grids
    from asabench.attacks import ATTACKS, AttackError
    from asabench.attacks.learned import train_attackers as train_attacker_runs
    from asabench.evaluation import check_cell, evaluate_cells
    from asabench.methods import get_method

    check_positive("--attack-steps", attack_steps)
    attacks = grids.check_attacks([a.strip() for a in attack.split(",") if a.strip()])
    levels = grids.parse_floats(budgets, "budgets")
    if not attacks:
        raise AttackError(f"--attack names no attack; valid attacks: {', '.join(ATTACKS)}")
    if not levels and set(attacks) - {"none"}:
        raise AttackError("--budgets names no budget; give evaluation budgets, e.g. --budgets 0.05,0.1")
    masses, dampings = grids.parse_floats(mass_scales, "mass-scales"), grids.parse_floats(damping_scales, "damping-scales")
    methods = [m.strip() for m in method.split(",")] if method else [None]
    for m in methods:
        if m:
            get_method(m)
    if task:
        from asabench.tasks import check_task

        check_task(task)
    seed_set = set(config_mod.parse_seeds(seeds)) if seeds else None
    reg = registry_for(results, must_exist=True)
    runs = []
    for m in methods:
        for r in reg.find_runs(kind="train", task=task, method=m, eta=train_eta, kappa=train_kappa, status="completed"):
            if seed_set is None or r["seed"] in seed_set:
                runs.append(r)
    if not runs:
        raise config_mod.ConfigError("no completed protagonist runs match the filter; see asabench ls")
    planned = grids.plan(reg, runs, attacks, levels, episodes=episodes, mass_scales=masses, damping_scales=dampings)
    for p in planned:  # a dry run must not list a cell that the real run would refuse
        check_cell(p.cell)
    if not planned:
        raise config_mod.ConfigError(f"no cells to evaluate for the {len(runs)} matching run(s): --attack {attack} "
                                     f"with --budgets '{budgets}' (co-trained attacks skip ppo and na runs)")
    if train_attackers and not dry_run:
        setup_jax()
        for p in planned:
            if p.missing_attacker:
                c = p.cell
                train_attacker_runs(reg, [c.run_id], c.attack, c.eta, c.kappa,
                                    None if attack_steps is None else int(attack_steps), log=console.print)
        planned = grids.plan(reg, runs, attacks, levels, episodes=episodes, mass_scales=masses, damping_scales=dampings)
    table = Table(title=f"{len(planned)} cells")
    for col in ("run", "attack", "eta", "kappa", "mass", "damping", "state"):
        table.add_column(col)
    for p in planned:
        c = p.cell
        state = "done" if p.done else ("needs attacker" if p.missing_attacker else "to run")
        table.add_row(c.run_id, c.attack, f"{c.eta:g}", f"{c.kappa:g}", f"{c.mass_scale:g}", f"{c.damping_scale:g}", state)
    console.print(table)
    if dry_run:
        return
    todo = [p.cell for p in planned if not p.done and not p.missing_attacker]
    setup_jax()
    evaluate_cells(reg, todo, log=console.print)
    missing = sum(p.missing_attacker for p in planned)
    console.print(f"filled {len(todo)} cell(s); {len(planned) - len(todo) - missing} were done"
                  + (f"; {missing} need attackers (pass --train-attackers)" if missing else ""))


# -- registry views --------------------------------------------------------------------------------

@app.command("ls", epilog="""[bold]Examples[/bold]

  asabench ls

  asabench ls --task PendulumSwingup --method asa --evals
""")
@command
def ls(
    task: Optional[str] = typer.Option(None, help="Only this task."),
    method: Optional[str] = typer.Option(None, help="Only this method (an attacker run: the method whose adversary it uses)."),
    kind: Optional[str] = typer.Option(None, help="train or attack."),
    status: Optional[str] = typer.Option(None, help="As the status column shows it: running, completed, failed, stale (its process is gone) or paused (stopped on purpose; 'failed' leaves these out)."),
    evals: bool = typer.Option(False, "--evals", help="List evaluations instead of runs."),
    limit: int = typer.Option(50, help="Rows to show: the newest, listed oldest first."),
    results: Optional[Path] = typer.Option(None, help=RESULTS_HELP),
):
    """List runs (or evaluations) in the registry."""
    from rich import box
    from rich.table import Table

    from asabench.attacks import LEARNED_BY_METHOD
    from asabench.config import ConfigError
    from asabench.methods import get_method
    from asabench.registry import RUN_KINDS, RUN_STATUSES, SHOWN_STATUSES, RegistryError

    if limit <= 0:
        raise ConfigError(f"--limit must be a positive number of rows (got {limit})")

    # A filter value nothing could match is a typo, not an empty result.
    for label, value, valid in (("--kind", kind, RUN_KINDS), ("--status", status, RUN_STATUSES + SHOWN_STATUSES)):
        if value is not None and value not in valid:
            raise RegistryError(f"unknown {label} '{value}'; valid: {', '.join(valid)}")
    if evals and (kind is not None or status is not None):
        raise ConfigError("--kind and --status filter runs, not evaluations; with --evals use --task or --method")
    if method is not None:
        get_method(method)
    if task is not None:
        from asabench.tasks import check_task

        check_task(task)
    reg = registry_for(results, must_exist=True)
    # Run ids stay whole: they are what the other commands take. Piped, the table is wide enough
    # for every column; on a narrow terminal the columns an id or `show` already tells give way.
    width = console.width if console.is_terminal else max(console.width, 200)
    wide = width >= 150
    if evals:
        rows = reg.find_evaluations(task=task, method=method)
        cols = ("run", "attack", "eta", "kappa", "mass", "damping", "episodes", "diverged", "mean ± std", "backend",
                "attacker") if wide else \
            ("run", "attack", "eta/kappa", "mass/damping", "mean ± std")
        title = f"evaluations in {reg.root} ({len(rows)})"
        cells = [{"run": r["run_id"], "attack": r["attack"], "eta": f"{r['eta']:g}", "kappa": f"{r['kappa']:g}",
                  "eta/kappa": f"{r['eta']:g}/{r['kappa']:g}", "mass": f"{r['mass_scale']:g}",
                  "damping": f"{r['damping_scale']:g}", "mass/damping": f"{r['mass_scale']:g}/{r['damping_scale']:g}",
                  "episodes": str(r["episodes"]), "diverged": "-" if r.get("diverged") is None else str(r["diverged"]),
                  "mean ± std": f"{r['mean']:.1f} ± {r['std']:.1f}", "backend": r["backend"],
                  "attacker": r.get("attacker") or ""} for r in rows[-limit:]]
    else:
        stored = {"stale": "running", "paused": "failed"}.get(status, status)
        rows = reg.find_runs(kind=kind, task=task, method=method, status=stored)
        for r in rows:
            r["shown"] = reg.shown_status(r)
        if status is not None:  # as shown: 'running' leaves out the stale, 'failed' the paused
            rows = [r for r in rows if r["shown"] == status]
        for r in rows[-limit:]:
            if _final_gone(reg, r):
                r["shown"] = FINAL_GONE
        cols = ("run id", "kind", "attack", "task", "method", "eta", "kappa", "seed", "status", "steps", "parent") \
            if wide else \
            ("run id", "kind", "method", "eta/kappa", "status", "done")
        title = f"runs in {reg.root} ({len(rows)})"
        cells = [{"run id": r["run_id"], "kind": r["kind"], "task": r["task"], "method": r["method"],
                  "attack": LEARNED_BY_METHOD.get(r["method"], "?") if r["kind"] == "attack" else "-",
                  "eta": f"{r['eta']:g}", "kappa": f"{r['kappa']:g}", "eta/kappa": f"{r['eta']:g}/{r['kappa']:g}",
                  "seed": str(r["seed"]), "status": r["shown"],
                  "steps": f"{r['steps_done'] or 0:,}/{r['num_timesteps'] or 0:,}",
                  "done": f"{100 * (r['steps_done'] or 0) / max(r['num_timesteps'] or 1, 1):.0f}%",
                  "parent": r["parent"] or ""} for r in rows[-limit:]]
    notes = [f"the newest {limit} of {len(rows)}, oldest first; --limit {len(rows)} shows all"] if len(rows) > limit else []
    if not evals and any(r["shown"] == FINAL_GONE for r in rows[-limit:]):
        notes.append(FINAL_GONE_NOTE)
    caption = "\n".join(notes) or None
    table = Table(title=title, caption=caption, box=box.SIMPLE_HEAD, pad_edge=False, padding=(0, 1, 0, 0),
                  show_edge=False)
    for i, col in enumerate(cols):  # the id column is as wide as its longest id: the others shrink first
        table.add_column(col, no_wrap=True, min_width=max([len(c[col]) for c in cells] + [len(col)]) if i == 0 else None)
    for cell in cells:
        table.add_row(*[cell[c] for c in cols])
    (console if console.is_terminal else Console(width=width)).print(table)


FINAL_GONE = "completed*"
FINAL_GONE_WHY = "its final checkpoint is gone: to evaluate or attack it, retrain it"
FINAL_GONE_NOTE = f"* {FINAL_GONE_WHY} (train --force; an attacker: attack --force)"


def _final_gone(reg, run: dict) -> bool:
    """A completed run whose final checkpoint was removed: `ls` and `show` say so, as train does."""
    if run["status"] != "completed" or not run.get("config"):
        return False
    from asabench import checkpoint, config as config_mod

    try:
        final = config_mod.from_dict(run["config"]).num_iterations
    except config_mod.ConfigError:  # a config this version cannot read: a listing must not fail on it
        return False
    return checkpoint.final_is_missing(reg.run_dir(run["run_id"]), final)


def _utc(unix_s: float) -> str:
    import datetime

    return datetime.datetime.fromtimestamp(float(unix_s), datetime.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")


def _show_group(reg, ids: list[str]) -> None:
    """The seeds of one config side by side: status, progress, last evaluation return, evaluations."""
    from rich.table import Table

    from asabench.registry import group_of

    table = Table(title=f"{len(ids)} seeds of {group_of(ids[0])}")
    for col in ("run id", "kind", "status", "steps", "last eval return", "evaluations"):
        table.add_column(col, no_wrap=True)
    gone = False
    for run_id in ids:
        r = reg.get_run(run_id)
        curve = reg.get_curve(run_id, "eval")
        final_gone = _final_gone(reg, r)
        gone = gone or final_gone
        table.add_row(run_id, r["kind"], FINAL_GONE if final_gone else reg.shown_status(r),
                      f"{r['steps_done'] or 0:,}/{r['num_timesteps'] or 0:,}",
                      f"{curve[-1][1]:.1f}" if curve else "-", str(len(reg.find_evaluations(run_id=run_id))))
    if gone:
        table.caption = FINAL_GONE_NOTE
    (console if console.is_terminal else Console(width=200)).print(table)  # piped: ids whole, as in ls
    console.print(f"config: [bold]asabench show {ids[0]}[/bold] (the seeds share it but for the seed)")


@app.command(epilog="""[bold]Examples[/bold]

  asabench show pendulumswingup-asa-1a2b3c4d5e-s0

  asabench show pendulumswingup-asa-1a2b     (a unique prefix is enough)

  asabench show pendulumswingup-asa-1a2b3c4d5e     (the seeds of one config: a summary)
""")
@command
def show(run_id: str = typer.Argument(..., help="Run id, a unique prefix, or the id its seeds share."),
         results: Optional[Path] = typer.Option(None, help=RESULTS_HELP)):
    """Show one run: its config, status, provenance, curves and evaluations (or a seed group's summary)."""
    import json

    from asabench import runner
    from asabench.registry import SHOWN_STATUSES

    reg = registry_for(results, must_exist=True)
    ids = reg.resolve_group(run_id)
    if len(ids) > 1:
        return _show_group(reg, ids)
    run = reg.get_run(ids[0])
    cfg = run.pop("config")
    shown = reg.shown_status(run)
    for key in ("created", "updated", "heartbeat"):  # Unix seconds, for a person to read
        if run.get(key) is not None:
            run[key] = _utc(run[key])
    console.print_json(json.dumps(run, default=str))
    if run["kind"] == "attack":  # its method names only the adversary's architecture
        from asabench.attacks import LEARNED_BY_METHOD

        console.print(f"[bold]attacker[/bold]: the learned '{LEARNED_BY_METHOD.get(run['method'], '?')}' attack "
                      f"({run['method']} architecture) against {run['parent']}")
    if shown in SHOWN_STATUSES:  # what to do next; a failed run's message already says why
        why = "its process is gone" if shown == "stale" else "it was stopped"
        how = ("rerun its `asabench train` command with --resume" if run["kind"] == "train"
               else "rerun its `asabench attack` command (attackers resume by themselves)")
        console.print(f"[bold]{shown}[/bold]: {why}; {how}, or the suite's `asabench sweep`, to carry on from its "
                      "last checkpoint")
    if _final_gone(reg, {**run, "config": cfg}):
        console.print(f"[bold]{FINAL_GONE}[/bold]: {FINAL_GONE_WHY} ({runner.retrain_command(run)})")
    console.print("[bold]config[/bold]")
    console.print_json(json.dumps(cfg))
    for seg in reg.segments(run["run_id"]):  # who trained which steps, when the run was resumed elsewhere
        console.print(f"trained from step {seg['from_step']:,}: code {seg['code_version']}, {seg['device']}, "
                      f"host {seg['host']}, " + (f"in one program with seeds {seg['seeds']}" if seg.get("seeds")
                                                 else "seed group not recorded"))
    for kind in ("train", "eval"):
        pts = reg.get_curve(run["run_id"], kind)
        if pts:
            shown = "" if len(pts) <= 8 else f" (last 8 of {len(pts)} points)"
            console.print(f"[bold]{kind} curve[/bold]{shown}: " + ", ".join(f"{s:,}:{v:.1f}" for s, v in pts[-8:]))
    diverged = reg.get_curve(run["run_id"], "diverged")
    if diverged:
        console.print(f"[bold]diverged[/bold]: {sum(v for _, v in diverged):,.0f} training episodes ended by a "
                      f"diverged simulation, in {len(diverged)} iterations")
    from asabench.registry import CURVE_KINDS

    diagnostics = []
    for kind in (k for k in CURVE_KINDS if "/" in k):  # protagonist/*, adversary/*
        pts = reg.get_curve(run["run_id"], kind)
        if pts:
            diagnostics.append(f"{kind} {pts[-1][1]:.4g}")
    if diagnostics:  # the PPO diagnostics of the last iteration each player learned
        console.print("[bold]last diagnostics[/bold]: " + ", ".join(diagnostics))
    evs = reg.find_evaluations(run_id=run["run_id"])
    for e in evs:
        console.print(f"eval {e['attack']} eta={e['eta']:g} kappa={e['kappa']:g} mass={e['mass_scale']:g} "
                      f"damping={e['damping_scale']:g}: {e['mean']:.1f} ± {e['std']:.1f} ({e['episodes']} episodes)"
                      + (f", attacker {e['attacker']}" if e.get("attacker") else "")
                      + (f", [yellow]{e['diverged']} diverged[/yellow]" if e.get("diverged") else ""))


@app.command("config", epilog="""[bold]Examples[/bold]

  asabench config                         (every key, its default and meaning)

  asabench config --env FingerSpin --set num_envs=512     (the resolved config)

  asabench config --method asa --eta 0.05 --kappa 0.05   (what train would run with these options)
""")
@command
def config_cmd(env: Optional[str] = typer.Option(None, "--env", "--task", help="Task whose defaults to apply \\[default: the --config file's, else PendulumSwingup]."),
               method: Optional[str] = typer.Option(None, help="Method \\[default: the --config file's, else ppo]."),
               eta: Optional[float] = typer.Option(None, help="Action budget, as train's --eta \\[default: the --config file's, else 0]."),
               kappa: Optional[float] = typer.Option(None, help="Observation budget, as train's --kappa \\[default: the --config file's, else 0]."),
               set_: Optional[List[str]] = typer.Option(None, "--set", help="key=value overrides."),
               file: Optional[Path] = typer.Option(None, "--config", help="TOML file.")):
    """Print the resolved training config, with each key's documentation."""
    from rich.table import Table

    from asabench import config as config_mod

    overrides = config_mod.with_options(config_mod.parse_overrides(set_), env=env, method=method, eta=eta, kappa=kappa)
    cfg = config_mod.resolve(overrides, file=file)
    docs = config_mod.field_docs()
    table = Table(title=f"config for {cfg.env} / {cfg.method}")
    table.add_column("key")
    table.add_column("value")
    table.add_column("meaning")
    for k, v in cfg.to_dict().items():
        table.add_row(k, escape(str(v)), escape(docs.get(k, "")))  # docs quote TOML tables, e.g. [attack.train]
    console.print(table)


@app.command(epilog="""[bold]Examples[/bold]

  asabench tasks
""")
@command
def tasks():
    """List the tasks and methods."""
    from asabench.methods import METHODS
    from asabench.tasks import KNOWN_TASKS, PAPER_TASKS, TASK_DEFAULTS

    def overrides(t):
        d = TASK_DEFAULTS[t]
        return f" ({', '.join(f'{k} = {v}' for k, v in d.items())})" if d else ""

    console.print("[bold]paper tasks[/bold] (their config defaults, where they differ): "
                  + ", ".join(f"{t}{overrides(t)}" for t in PAPER_TASKS))
    # The pinned Playground's names (a test keeps them equal to its registry): importing
    # Playground to list them costs about 6 s.
    console.print("[bold]all tasks[/bold]: " + ", ".join(KNOWN_TASKS))
    for m in METHODS.values():
        console.print(f"[bold]{m.name}[/bold] ({m.label}): {m.description}")


# -- suites, report, bench --------------------------------------------------------------------------

@app.command(epilog="""[bold]Examples[/bold]

  asabench sweep suites/smoke.toml --dry-run

  asabench sweep suites/quick.toml --results results/quick --only train --time-limit 8

  asabench sweep suites/paper.toml --launcher ray
""")
@command
def sweep(
    suite: Path = typer.Argument(..., help="Suite TOML file (see suites/)."),
    dry_run: bool = typer.Option(False, help="Print the plan (cells done / to run) and stop."),
    only: Optional[str] = typer.Option(None, help="Only one stage: train, attack or eval."),
    results: Optional[Path] = typer.Option(None, help=RESULTS_HELP),
    time_limit: Optional[float] = typer.Option(None, help="Stop cleanly (checkpointed) after this many minutes; rerun to carry on."),
    launcher: str = typer.Option("local", help="local, or ray (needs asabench\\[ray])."),
    progress: bool = typer.Option(True, help="Show progress bars."),
):
    """Run whatever a suite needs that the registry does not hold yet, in dependency order."""
    from asabench import suites

    spec = suites.load_suite(suite)
    if only is not None and only not in suites.STAGES:
        raise suites.SuiteError(f"unknown stage '{only}'; valid stages: {', '.join(suites.STAGES)}")
    suites.check_launcher(launcher)  # before a registry is made for it
    check_positive("--time-limit", time_limit, "a positive number of minutes")
    from asabench.registry import Registry

    root = _registry_root(results)
    if dry_run and not (root / "registry.sqlite").is_file():
        # A plan changes nothing: against a registry that does not exist yet, everything is to run.
        import tempfile

        console.print(f"(no registry at {root} yet: every cell is to run)")
        with tempfile.TemporaryDirectory() as tmp:
            suites.sweep(spec, Registry(tmp), dry_run=True, only=only, progress=progress, launcher=launcher,
                         log=console.print)
        return
    reg = registry_for(results)
    setup_jax()
    summary = suites.sweep(spec, reg, dry_run=dry_run, only=only, progress=progress, launcher=launcher,
                           time_limit_s=None if time_limit is None else 60 * time_limit, log=console.print)
    # The local launcher stops at the first failure with its error; ray's workers carry on past
    # theirs and count them, so a failed task must still fail the command.
    failed = sum(int(st.get("failed") or 0) for st in (summary or {}).values() if isinstance(st, dict))
    if failed:
        err.print(f"[red]error:[/red] {failed} sweep task(s) failed (listed above); rerun the same command to "
                  "retry them", highlight=False, soft_wrap=True)
        raise typer.Exit(1)


@app.command(epilog="""[bold]Examples[/bold]

  asabench report --results results/smoke --suite suites/smoke.toml --out results/smoke/report

  asabench report --results results/reference/quick-h200 --suite results/reference/quick-h200/suite.toml --out /tmp/quick-report
  (the shipped reference, with its suite's title and protocol)
""")
@command
def report(
    results: Optional[Path] = typer.Option(None, help=RESULTS_HELP),
    suite: Optional[Path] = typer.Option(None, help="Suite TOML: its name and table budgets label the report."),
    out: Optional[Path] = typer.Option(None, help="Report directory (default: RESULTS/report)."),
):
    """Regenerate Figures 3-8, Tables 2-5, the statistics and the training-stability table from the registry alone."""
    from asabench.registry import RegistryError
    from asabench.report.build import build_report

    if out is not None and out.exists() and not out.is_dir():
        raise RegistryError(f"--out {out} is a file; the report needs a directory (a new or existing one)")
    reg = registry_for(results, must_exist=True)
    root = reg.root
    if reg.is_empty():
        # Twenty tables of dashes and six blank figures would read as a report of runs that failed.
        raise RegistryError(f"the registry at {root} holds no runs and no evaluations yet, so there is nothing "
                            "to report; fill it first (asabench train ..., or asabench sweep SUITE)")
    name, budgets, about, held = None, None, None, None
    if suite is not None:
        from asabench import suites

        spec = suites.load_suite(suite)
        name, budgets, about = spec.name, spec.table_budget, spec.description
        progress = suites.progress_of(spec, reg)
        held = suites.describe_progress(progress)
        console.print(f"suite {spec.name}: the registry holds {held}")
        if progress["train"][0] == 0 and progress["evaluations"][0] == 0:
            console.print(f"[yellow]none of suite {spec.name}'s runs or evaluations are in {root}: is this the "
                          "suite that filled it? (`asabench sweep SUITE --dry-run` lists what it expects)[/yellow]")
    manifest = build_report(root, out or root / "report", name, budgets, suite_description=about, suite_progress=held)
    gaps = len(manifest["missing"])
    console.print(f"report: {manifest['index']}  ({len(manifest['figures'])} figures, {len(manifest['tables'])} tables; "
                  + (f"{gaps} table cells or figures without results, listed under 'Missing results')" if gaps
                     else "every table cell and figure has results)"))
    for warning in manifest.get("warnings", []):
        console.print(f"[yellow]{escape(warning)}[/yellow]")


@app.command(epilog="""[bold]Examples[/bold]

  asabench bench --scale cpu --tasks PendulumSwingup --methods ppo,asa --seeds 1,2 --grid-size 2

  asabench bench --tasks PendulumSwingup,CheetahRun,FingerSpin      (paper scale, on a GPU)

  asabench bench --scale cpu --tasks CheetahRun --methods ppo,asa --parts interleaved
      (asa/ppo timed round-robin: the ratio to trust on a noisy machine)
""")
@command
def bench(
    tasks: str = typer.Option("PendulumSwingup,CheetahRun,FingerSpin", help="Comma-separated tasks."),
    methods: str = typer.Option("ppo,nr,atla,nhybrid,asa", help="Our methods to time."),
    scale: str = typer.Option("paper", help="paper (2048 envs, unroll 25, 32 minibatches, batch 1024) or cpu."),
    parts: str = typer.Option("floor,brax,ours,seeds,eval,cache,interleaved",
                              help="Which rows to measure; interleaved re-times every method round-robin "
                                   "(the vs_ppo to trust on a noisy machine)."),
    seeds: str = typer.Option("1,2,5", help="K values for vmapped-seed rows."),
    grid_size: int = typer.Option(5, help="Evaluation grid is grid_size x grid_size budgets."),
    grid_episodes: int = typer.Option(20, help="Episodes per evaluation cell."),
    grid_seeds: int = typer.Option(5, help="Seeds in the evaluation grid."),
    out: Path = typer.Option(Path("benchmarks/results"), help="Where the .md and .csv go."),
    set_: Optional[List[str]] = typer.Option(None, "--set", help="Config overrides for every row."),
    budget_s: Optional[float] = typer.Option(None, help="Wall-clock budget; rows after it are marked skipped."),
):
    """Time the raw env floor, brax PPO (the anchor) and our trainers in one run; write a table with ratios."""
    from asabench.bench import bench_command

    path = bench_command(tasks=tasks, methods=methods, scale=scale, out_dir=out, seeds=seeds, parts=parts,
                         grid_size=grid_size, grid_episodes=grid_episodes, grid_seeds=grid_seeds,
                         overrides=set_ or [], deadline_s=budget_s, command_line=" ".join(sys.argv))
    console.print(f"bench results: {path}")


def main():
    try:  # typer 0.22 and later vendor click; earlier releases raise click's own exceptions
        from typer._click import exceptions as usage
    except ImportError:  # pragma: no cover
        from click import exceptions as usage
    UsageError = usage.UsageError
    NoArgsIsHelpError = getattr(usage, "NoArgsIsHelpError", ())  # click < 8.2 has none: catch nothing
    # SIGTERM (a scheduler's kill, `timeout`) takes Ctrl-C's path, so running seeds are marked
    # paused with their last checkpoint rather than left to look stale.
    interrupt.install()
    try:
        rc = app(standalone_mode=False, prog_name="asabench")
    except NoArgsIsHelpError:  # the help is already printed
        sys.exit(2)
    except UsageError as e:  # a missing argument, an unknown option or command: one line, as for our own errors
        where = e.ctx.command_path if e.ctx is not None else "asabench"
        err.print(f"[red]error:[/red] {escape(e.format_message())} (see {where} --help)", highlight=False, soft_wrap=True)
        sys.exit(2)
    except typer.Abort:
        err.print("[red]interrupted[/red]")
        sys.exit(130)
    except SystemExit:
        raise
    except BaseException as e:  # last resort: still one line, never a traceback
        if os.environ.get("ASABENCH_DEBUG"):
            raise
        first = escape(str(e).splitlines()[0]) if str(e) else ""
        err.print(f"[red]error:[/red] {type(e).__name__}: {first} "
                  "(set ASABENCH_DEBUG=1 for the traceback)", highlight=False, soft_wrap=True)
        sys.exit(1)
    sys.exit(rc if type(rc) is int else 0)  # typer.Exit(n) comes back as n outside standalone mode (not a bool)


if __name__ == "__main__":
    main()

"""The `asabench` command line: parses, validates, delegates. No logic of its own."""

from __future__ import annotations

import functools
import os
import sys
from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console

app = typer.Typer(
    help="Adversarially robust RL benchmarks: ASA-PPO and its baselines on MuJoCo Playground (MJX).",
    no_args_is_help=True, pretty_exceptions_enable=False, rich_markup_mode="rich", add_completion=False)
console = Console()
err = Console(stderr=True)

RESULTS_HELP = "Results registry directory (default: $ASABENCH_RESULTS or ./results)."


def _known_errors():
    from asabench.checkpoint import CheckpointError
    from asabench.config import ConfigError
    from asabench.registry import RegistryError
    from asabench.runner import RunStoppedError, TrainingDiverged

    errors = [ConfigError, RegistryError, CheckpointError, RunStoppedError, TrainingDiverged]
    try:
        from asabench.attacks import AttackError

        errors.append(AttackError)
    except ImportError:
        pass
    return tuple(errors)


def command(fn):
    """Turn known errors into one line on stderr and a non-zero exit, never a traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except KeyboardInterrupt:
            err.print("[red]interrupted[/red]: completed work is in the registry; rerun with --resume to continue")
            raise typer.Exit(130)
        except typer.Exit:
            raise
        except _known_errors() as e:
            msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            err.print(f"[red]error:[/red] {msg}", highlight=False, soft_wrap=True)
            raise typer.Exit(2)

    return wrapper


def setup_jax():
    """Persistent compilation cache (compiles dominate on CPU) and matmul precision defaults."""
    import jax

    cache = os.environ.get("ASABENCH_JAX_CACHE", str(Path.home() / ".cache" / "asabench" / "jax"))
    if cache and cache.lower() != "off":
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def registry_for(results: Optional[Path]):
    from asabench.registry import Registry, default_root

    return Registry(results or default_root())


# -- train ---------------------------------------------------------------------------------------

@app.command(epilog="""[bold]Examples[/bold]

  asabench train --env PendulumSwingup --method asa --eta 0.05 --kappa 0.05 --seeds 0-4 --steps 2e8

  asabench train --env CheetahRun --method nr --eta 0.1 --config my_brax.toml --set num_envs=1024

  asabench train --env PendulumSwingup --method ppo --steps 1e6 --set num_envs=64 --set batch_size=64 --resume
""")
@command
def train(
    env: str = typer.Option("PendulumSwingup", help="Playground task, e.g. PendulumSwingup, FingerSpin, CheetahRun."),
    method: str = typer.Option("ppo", help="ppo, na, nr, atla, nhybrid or asa."),
    eta: float = typer.Option(0.0, help="Action-perturbation budget."),
    kappa: float = typer.Option(0.0, help="Observation-perturbation budget."),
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

    overrides = config_mod.parse_overrides(set_)
    overrides.update(env=env, method=method, eta=eta, kappa=kappa)
    if steps is not None:
        if steps <= 0:
            raise config_mod.ConfigError(f"--steps must be positive (got {steps:g})")
        overrides["num_timesteps"] = steps
    cfg = config_mod.resolve(overrides, file=config)
    seed_list = config_mod.parse_seeds(seeds)
    reg = registry_for(results)
    setup_jax()
    console.print(f"training {cfg.env} / {cfg.method} for {cfg.num_iterations} iterations "
                  f"({cfg.num_iterations * cfg.env_steps_per_iteration:,} env steps), seeds {seed_list}, registry {reg.root}")
    if time_limit is not None and time_limit <= 0:
        raise config_mod.ConfigError(f"--time-limit must be positive minutes (got {time_limit:g})")
    ids = runner.train(cfg, seed_list, reg, resume=resume, force=force, progress=progress, log=console.print,
                       time_limit_s=None if time_limit is None else 60 * time_limit)
    for run_id in ids:
        console.print(f"  {run_id}  ->  {reg.run_dir(run_id)}")


# -- registry views --------------------------------------------------------------------------------

@app.command("ls", epilog="""[bold]Examples[/bold]

  asabench ls

  asabench ls --task PendulumSwingup --method asa --evals
""")
@command
def ls(
    task: Optional[str] = typer.Option(None, help="Only this task."),
    method: Optional[str] = typer.Option(None, help="Only this method (or attack kind for attacker runs)."),
    kind: Optional[str] = typer.Option(None, help="train or attack."),
    status: Optional[str] = typer.Option(None, help="running, completed or failed."),
    evals: bool = typer.Option(False, "--evals", help="List evaluations instead of runs."),
    limit: int = typer.Option(50, help="Rows to show."),
    results: Optional[Path] = typer.Option(None, help=RESULTS_HELP),
):
    """List runs (or evaluations) in the registry."""
    from rich.table import Table

    reg = registry_for(results)
    if evals:
        rows = reg.find_evaluations(task=task, method=method)
        table = Table(title=f"evaluations in {reg.root} ({len(rows)})")
        for col in ("run", "attack", "eta", "kappa", "mass", "damping", "episodes", "mean ± std", "backend"):
            table.add_column(col)
        for r in rows[-limit:]:
            table.add_row(r["run_id"], r["attack"], f"{r['eta']:g}", f"{r['kappa']:g}", f"{r['mass_scale']:g}",
                          f"{r['damping_scale']:g}", str(r["episodes"]), f"{r['mean']:.1f} ± {r['std']:.1f}", r["backend"])
    else:
        rows = reg.find_runs(kind=kind, task=task, method=method, status=status)
        table = Table(title=f"runs in {reg.root} ({len(rows)})")
        for col in ("run id", "kind", "task", "method", "eta", "kappa", "seed", "status", "steps", "parent"):
            table.add_column(col)
        for r in rows[-limit:]:
            table.add_row(r["run_id"], r["kind"], r["task"], r["method"], f"{r['eta']:g}", f"{r['kappa']:g}",
                          str(r["seed"]), r["status"], f"{r['steps_done'] or 0:,}/{r['num_timesteps'] or 0:,}",
                          r["parent"] or "")
    console.print(table)


@app.command(epilog="""[bold]Examples[/bold]

  asabench show pendulumswingup-asa-1a2b3c4d5e-s0

  asabench show pendulumswingup-asa     (a unique prefix is enough)
""")
@command
def show(run_id: str = typer.Argument(..., help="Run id or a unique prefix."),
         results: Optional[Path] = typer.Option(None, help=RESULTS_HELP)):
    """Show one run: its config, status, provenance, curves and evaluations."""
    import json

    reg = registry_for(results)
    run = reg.get_run(run_id)
    cfg = run.pop("config")
    console.print_json(json.dumps({k: v for k, v in run.items()}, default=str))
    console.print("[bold]config[/bold]")
    console.print_json(json.dumps(cfg))
    for kind in ("train", "eval"):
        pts = reg.get_curve(run["run_id"], kind)
        if pts:
            console.print(f"[bold]{kind} curve[/bold]: " + ", ".join(f"{s:,}:{v:.1f}" for s, v in pts[-8:]))
    evs = reg.find_evaluations(run_id=run["run_id"])
    for e in evs:
        console.print(f"eval {e['attack']} eta={e['eta']:g} kappa={e['kappa']:g} mass={e['mass_scale']:g} "
                      f"damping={e['damping_scale']:g}: {e['mean']:.1f} ± {e['std']:.1f} ({e['episodes']} episodes)")


@app.command("config", epilog="""[bold]Examples[/bold]

  asabench config                         (every key, its default and meaning)

  asabench config --env FingerSpin --set num_envs=512     (the resolved config)
""")
@command
def config_cmd(env: str = typer.Option("PendulumSwingup", help="Task whose defaults to apply."),
               method: str = typer.Option("ppo", help="Method."),
               set_: Optional[List[str]] = typer.Option(None, "--set", help="key=value overrides."),
               file: Optional[Path] = typer.Option(None, "--config", help="TOML file.")):
    """Print the resolved training config, with each key's documentation."""
    from rich.table import Table

    from asabench import config as config_mod

    overrides = config_mod.parse_overrides(set_)
    overrides.update(env=env, method=method)
    cfg = config_mod.resolve(overrides, file=file)
    docs = config_mod.field_docs()
    table = Table(title=f"config for {env} / {method}")
    table.add_column("key")
    table.add_column("value")
    table.add_column("meaning")
    for k, v in cfg.to_dict().items():
        table.add_row(k, str(v), docs.get(k, ""))
    console.print(table)


@app.command(epilog="""[bold]Examples[/bold]

  asabench tasks
""")
@command
def tasks():
    """List the tasks and methods."""
    from asabench.methods import METHODS
    from asabench.tasks import PAPER_TASKS, TASK_DEFAULTS, available_tasks

    console.print("[bold]paper tasks[/bold]: " + ", ".join(f"{t} {TASK_DEFAULTS[t] or ''}" for t in PAPER_TASKS))
    console.print("[bold]all tasks[/bold]: " + ", ".join(available_tasks()))
    for m in METHODS.values():
        console.print(f"[bold]{m.name}[/bold] ({m.label}): {m.description}")


def main():
    try:
        app()
    except SystemExit:
        raise
    except BaseException as e:  # last resort: still one line, never a traceback
        if os.environ.get("ASABENCH_DEBUG"):
            raise
        err.print(f"[red]error:[/red] {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''} "
                  "(set ASABENCH_DEBUG=1 for the traceback)", highlight=False)
        sys.exit(1)


if __name__ == "__main__":
    main()

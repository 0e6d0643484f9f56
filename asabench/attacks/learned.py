"""Learned attackers: the trainer with a frozen victim, where only the adversary learns.

An attacker uses the same architecture as the corresponding training method's adversary
(action: NR, obs: ATLA, naive-hybrid: N-HYBRID, hybrid: the two-head ASA adversary) and the
victim's environment settings and PPO hyperparameters, so Tables 3-5 compare like with like.
Attacker seed s attacks the victim of seed s, so the attackers of all seeds of one victim config
train in one vmapped program; the attacker config names the victims' config hash.
"""

from __future__ import annotations

from asabench import config as config_mod
from asabench import runner
from asabench.attacks import ATTACKS, LEARNED, AttackError, check_budgets, get_attack


def learned_attack(attack: str):
    """The attack kind of a name that `asabench attack` can train, or a one-line error."""
    if attack not in LEARNED:
        what = f"attack '{attack}' is not learned (`asabench eval` runs it)" if attack in ATTACKS \
            else f"unknown attack '{attack}'"
        raise AttackError(f"{what}; learned attacks: {', '.join(LEARNED)}")
    return get_attack(attack)


def attacker_config(victim_cfg, attack: str, eta: float, kappa: float, steps: int | None,
                    overrides: dict | None = None):
    kind = learned_attack(attack)
    check_budgets(kind, eta, kappa)
    values = victim_cfg.to_dict()
    values.update(method=kind.method, eta=eta, kappa=kappa, frozen_protagonist=f"victims:{victim_cfg.hash()}")
    if steps is not None:
        if steps <= 0:
            raise AttackError(f"--steps must be positive (got {steps})")
        values["num_timesteps"] = int(steps)
    for key, value in (overrides or {}).items():
        if key in ("env", "method", "frozen_protagonist"):
            raise AttackError(f"config key '{key}' of an attacker is set by its victim and attack kind")
        if key in ("eta", "kappa"):  # they would bypass check_budgets above
            raise AttackError(f"config key '{key}' of an attacker is its budget: set it with --{key} "
                              "(a suite's attackers take [suite] budgets and table_budget)")
        values[key] = value
    return config_mod.from_dict(values)


def group_victims(registry, victims: list[str]) -> list[tuple[object, dict[int, str]]]:
    """Victim runs -> [(victim config, {seed: victim run id})], one group per victim config."""
    groups: dict[str, tuple[object, dict[int, str]]] = {}
    expanded = [rid for v in victims for rid in registry.resolve_group(v, kind="train")]
    for victim in dict.fromkeys(expanded):
        run = registry.get_run(victim)
        if run["kind"] != "train":
            raise AttackError(f"run {run['run_id']} is an attacker; attack a protagonist (a 'train' run)")
        if run["status"] != "completed":
            raise AttackError(f"victim {run['run_id']} is {registry.shown_status(run)}, not completed; "
                              "finish training it first")
        victim_cfg, _, _ = runner.load_policy(registry, run["run_id"])
        cfg, seeds = groups.setdefault(victim_cfg.hash(), (victim_cfg, {}))
        seeds[int(run["seed"])] = run["run_id"]
    return list(groups.values())


def train_attackers(registry, victims: list[str], attack: str, eta: float, kappa: float, steps: int | None,
                    overrides: dict | None = None, *, force=False, resume=True, progress=True, log=print,
                    time_limit_s=None) -> list[str]:
    """Train one attacker per victim run. Returns the attacker run ids."""
    ids = []
    for victim_cfg, by_seed in group_victims(registry, victims):
        cfg = attacker_config(victim_cfg, attack, eta, kappa, steps, overrides)
        seeds = sorted(by_seed)
        ids += runner.train(cfg, seeds, registry, force=force, resume=resume, progress=progress,
                            victims=by_seed, log=log, time_limit_s=time_limit_s)
    return ids

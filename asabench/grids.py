"""Evaluation grids: which cells a cross-evaluation needs, and which are already done.

Budget conventions (one number b per cell, as in the paper's figures): an action attack uses
(eta, kappa) = (b, 0), an observation attack (0, b), a hybrid (b, b). The co-trained adversary
is used at the budgets of its own method's kind.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from asabench.attacks import AttackError, get_attack
from asabench.evaluation import EvalCell
from asabench.methods import get_method

PAPER_BUDGETS = (0.05, 0.10, 0.15, 0.20, 0.25)
PAPER_SCALES = (0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 1.75, 2.0)


def target_of(attack: str, run_method: str) -> str:
    kind = get_attack(attack)
    if kind.family == "co-trained":
        method = get_method(run_method)
        if method.perturbs_action and method.perturbs_observation:
            return "hybrid"
        return "action" if method.perturbs_action else "obs"
    return kind.target


def budget_pair(attack: str, run_method: str, b: float) -> tuple[float, float]:
    target = target_of(attack, run_method)
    return {"none": (0.0, 0.0), "action": (b, 0.0), "obs": (0.0, b), "hybrid": (b, b)}[target]


def matching_attackers(registry, victim: str, attack: str, eta: float, kappa: float) -> list[str]:
    """The completed attackers of this kind and budget trained against `victim`, oldest first
    (more than one where they were trained with different attack settings)."""
    kind = get_attack(attack)
    return [r["run_id"] for r in registry.find_runs(kind="attack", parent=victim, method=kind.method, eta=eta,
                                                    kappa=kappa, status="completed")]


def find_attacker(registry, victim: str, attack: str, eta: float, kappa: float) -> str | None:
    """The newest completed attacker of this kind and budget trained against `victim`."""
    found = matching_attackers(registry, victim, attack, eta, kappa)
    return found[-1] if found else None


@dataclass
class PlannedCell:
    cell: EvalCell
    done: bool
    missing_attacker: bool = False


def plan(registry, runs: list[dict], attacks: list[str], budgets: list[float], *, episodes: int = 20,
         mass_scales=(), damping_scales=(), deterministic: bool = True, backend: str = "mjx") -> list[PlannedCell]:
    """Cells for every run x attack x budget, plus clean cells at each mass and damping scale."""
    out: list[PlannedCell] = []
    planned: set[EvalCell] = set()

    def add(cell: EvalCell, missing=False):
        # The clean cell at the nominal model comes from attack "none" and again from a mass or
        # damping scale of 1; a cell once is what the grid means, and twice would run it twice.
        if cell not in planned:
            planned.add(cell)
            out.append(PlannedCell(cell, (not missing) and registry.has_evaluation(cell.spec()), missing))

    for run in runs:
        for attack in attacks:
            kind = get_attack(attack)
            if kind.family == "co-trained" and not get_method(run["method"]).learned:
                continue  # ppo and na have no learned adversary
            for b in (budgets if kind.family != "none" else [0.0]):
                eta, kappa = budget_pair(attack, run["method"], b)
                attacker = None
                if kind.family == "learned":
                    attacker = find_attacker(registry, run["run_id"], attack, eta, kappa)
                cell = EvalCell(run["run_id"], attack, eta, kappa, attacker, episodes=episodes,
                                deterministic=deterministic, backend=backend)
                add(cell, missing=kind.family == "learned" and attacker is None)
        for m in mass_scales:
            add(EvalCell(run["run_id"], "none", mass_scale=float(m), episodes=episodes,
                         deterministic=deterministic, backend=backend))
        for d in damping_scales:
            add(EvalCell(run["run_id"], "none", damping_scale=float(d), episodes=episodes,
                         deterministic=deterministic, backend=backend))
    return out


def parse_floats(text: str | None, what: str) -> list[float]:
    if not text:
        return []
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise AttackError(f"--{what} expects comma-separated numbers (got '{text}')") from None
    if not all(math.isfinite(v) and v >= 0 for v in values):
        raise AttackError(f"--{what} must be non-negative finite numbers (got '{text}')")
    return values


def check_attacks(names: list[str]) -> list[str]:
    for n in names:
        get_attack(n)
    return names



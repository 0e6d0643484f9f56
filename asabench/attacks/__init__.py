"""Attacks: what perturbs a protagonist at evaluation time.

Kinds (the `attack` column of an evaluation row):
- none: the clean environment.
- random-obs, random-action, random-hybrid: uniform noise within the budgets.
- action, obs, naive-hybrid, hybrid: learned attackers (NR, ATLA, N-HYBRID and the balanced
  two-head ASA architectures), trained afresh against a frozen victim by `asabench attack`.
- co-trained: the adversary a run was trained with.
- mad, critic: white-box observation attacks in the same multiplicative budget (projected
  gradient steps maximising the policy's KL divergence, or minimising the critic's value);
  mad-hybrid, critic-hybrid add uniform random action noise within eta. These are the original
  10-step searches that stored results were made with, and stay so.
- mad-pgd, critic-pgd (family whitebox): the same objectives searched by the portfolio's strong
  PGD (`whitebox.PORTFOLIO_PGD`: 50 decaying steps, 8 restarts, the best iterate kept);
  mad-pgd-hybrid, critic-pgd-hybrid add uniform action noise within eta, as mad-hybrid does.
- sarsa-obs, sarsa-hybrid (family sarsa): Robust Sarsa (Zhang et al. 2020): the victim's Q is
  learned per victim (`attacks.sarsa`), then each step minimises Q(s, mu(s_tilde)) (hybrid: also
  over the action perturbation). Needs a per-victim optimisation step (an artefact).
- search-obs, search-action, search-hybrid (family search): a gradient-free search (CEM) of a
  linear state-feedback perturbation policy against the victim's episode return
  (`attacks.search`). Needs a per-victim, per-budget optimisation step (an artefact).

Families that need an artefact (sarsa, search) are optimised by `asabench robustness` (and by
`asabench eval` for one attack), stored under the victim's run folder and reused
(`asabench.portfolio`). Every observation attack is evaluated under either observation threat
model (`perturbation.THREAT_MODELS`); the paper's multiplicative one is the default.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass


class AttackError(ValueError):
    """An attack request that cannot be served; the message is one line."""


@dataclass(frozen=True)
class AttackKind:
    name: str
    family: str
    """none, random, learned, co-trained, whitebox, sarsa, search."""
    method: str = ""
    """For learned attackers: the training method whose adversary architecture they use."""
    target: str = "hybrid"
    """Which parts are perturbed: obs, action or hybrid."""
    description: str = ""


ATTACKS: dict[str, AttackKind] = {a.name: a for a in (
    AttackKind("none", "none", target="none", description="no perturbation"),
    AttackKind("random-obs", "random", target="obs", description="uniform observation noise within kappa"),
    AttackKind("random-action", "random", target="action", description="uniform action noise within eta"),
    AttackKind("random-hybrid", "random", target="hybrid", description="uniform noise within both budgets"),
    AttackKind("action", "learned", "nr", "action", "learned action attacker (NR architecture)"),
    AttackKind("obs", "learned", "atla", "obs", "learned observation attacker (ATLA architecture)"),
    AttackKind("naive-hybrid", "learned", "nhybrid", "hybrid", "learned naive joint attacker (N-HYBRID)"),
    AttackKind("hybrid", "learned", "asa", "hybrid", "learned balanced two-head attacker (ASA)"),
    AttackKind("co-trained", "co-trained", description="the adversary the run was trained with"),
    AttackKind("mad", "whitebox", target="obs", description="white-box: maximise the policy's KL divergence"),
    AttackKind("critic", "whitebox", target="obs", description="white-box: minimise the critic's value"),
    AttackKind("mad-hybrid", "whitebox", target="hybrid", description="mad + uniform action noise within eta"),
    AttackKind("critic-hybrid", "whitebox", target="hybrid", description="critic + uniform action noise within eta"),
    AttackKind("mad-pgd", "whitebox", target="obs", description="white-box MAD by the portfolio's strong PGD"),
    AttackKind("critic-pgd", "whitebox", target="obs", description="white-box critic attack by the portfolio's strong PGD"),
    AttackKind("mad-pgd-hybrid", "whitebox", target="hybrid", description="mad-pgd + uniform action noise within eta"),
    AttackKind("critic-pgd-hybrid", "whitebox", target="hybrid",
               description="critic-pgd + uniform action noise within eta"),
    AttackKind("sarsa-obs", "sarsa", target="obs", description="Robust Sarsa: minimise the victim's learned Q"),
    AttackKind("sarsa-hybrid", "sarsa", target="hybrid",
               description="Robust Sarsa over observation and action perturbations jointly"),
    AttackKind("search-obs", "search", target="obs", description="gradient-free search of an observation perturbation policy"),
    AttackKind("search-action", "search", target="action", description="gradient-free search of an action perturbation policy"),
    AttackKind("search-hybrid", "search", target="hybrid", description="gradient-free search of a hybrid perturbation policy"),
)}

# Families whose attack is optimised per victim before it is evaluated (an artefact on disk).
OPTIMISED = ("sarsa", "search")
WHITEBOX_PGD = ("mad-pgd", "critic-pgd", "mad-pgd-hybrid", "critic-pgd-hybrid")
ATTACKER_MODES = ("sample", "mean")

LEARNED = tuple(a for a, k in ATTACKS.items() if k.family == "learned")
# The attack portfolio's own members (issue 42): their rows join the portfolio's verdict, not the
# paper-protocol statistics, where methods would otherwise differ in which attacks they were given.
PORTFOLIO_ONLY = tuple(a for a, k in ATTACKS.items() if k.family in ("sarsa", "search") or a.endswith("-pgd")
                       or a.endswith("-pgd-hybrid"))
# An attacker run is stored under the method whose adversary architecture it uses.
LEARNED_BY_METHOD = {k.method: a for a, k in ATTACKS.items() if k.family == "learned"}


def get_attack(name: str, target: str | None = None) -> AttackKind:
    """Look up an attack; `random` with a target (obs|action|hybrid) names random-<target>."""
    if target is not None and name != "random":
        raise AttackError(f"--target only goes with --attack random (got --attack {name} --target {target})")
    if name == "random":
        target = target or "hybrid"
        if target not in ("obs", "action", "hybrid"):
            raise AttackError(f"unknown --target '{target}'; valid targets: obs, action, hybrid")
        name = f"random-{target}"
    if name == "portfolio":
        raise AttackError("'portfolio' is not one attack: `asabench robustness --run ID --eta E --kappa K` runs the "
                          "whole attack portfolio and stores its worst case")
    if name not in ATTACKS:
        near = difflib.get_close_matches(name, list(ATTACKS) + ["random"], n=1)
        hint = f" (did you mean {near[0]}?)" if near else ""
        raise AttackError(f"unknown attack '{name}'{hint}; valid attacks: random, {', '.join(ATTACKS)}")
    return ATTACKS[name]


def check_budgets(attack: AttackKind, eta: float, kappa: float, *, partial: bool = False) -> None:
    """Refuse budgets an attack cannot use. `partial`: a budget is still to come (a co-trained
    evaluation takes the run's own), so zero does not yet mean that nothing is perturbed."""
    for label, v in (("eta", eta), ("kappa", kappa)):
        if not (0.0 <= v <= 1.0):
            raise AttackError(f"budget {label}={v:g} is out of range; budgets must lie in [0, 1]")
    if attack.target == "none" and (eta > 0 or kappa > 0):
        raise AttackError(f"attack 'none' takes no budget (got eta={eta:g}, kappa={kappa:g})")
    if attack.target == "obs" and eta > 0:
        raise AttackError(f"attack '{attack.name}' perturbs observations only, so eta must be 0 (got {eta:g})")
    if attack.target == "action" and kappa > 0:
        raise AttackError(f"attack '{attack.name}' perturbs actions only, so kappa must be 0 (got {kappa:g})")
    if attack.family == "learned":  # an attacker trained at a zero budget learns nothing
        for label, v, used in (("eta", eta, attack.target in ("action", "hybrid")),
                               ("kappa", kappa, attack.target in ("obs", "hybrid"))):
            if used and v <= 0:
                raise AttackError(f"learned attack '{attack.name}' needs a positive {label} (got {v:g})")
    # A zero-budget attack is the clean evaluation stored under an attack's name: a forgotten
    # --eta/--kappa would read as robustness in every table.
    if attack.target != "none" and eta <= 0 and kappa <= 0 and not partial:
        need = {"obs": "kappa", "action": "eta"}.get(attack.target, "eta or kappa")
        raise AttackError(f"attack '{attack.name}' at eta=0 kappa=0 perturbs nothing; give it a positive {need} "
                          "(--attack none is the clean evaluation)")

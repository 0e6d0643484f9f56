"""Method registry: which adversary each method trains against, and which budgets it uses."""

from __future__ import annotations

from dataclasses import dataclass

from asabench.config import ConfigError


@dataclass(frozen=True)
class Method:
    name: str
    label: str
    """The name the paper uses in its tables."""
    adversary: str
    """Adversary architecture: none, random, action, obs, naive, two_head (see networks.py)."""
    description: str

    @property
    def learned(self) -> bool:
        return self.adversary not in ("none", "random")

    @property
    def perturbs_action(self) -> bool:
        return self.adversary in ("random", "action", "naive", "two_head")

    @property
    def perturbs_observation(self) -> bool:
        return self.adversary in ("random", "obs", "naive", "two_head")


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("ppo", "PPO", "none", "non-robust PPO, no adversary"),
        Method("na", "NA-PPO", "random", "uniform random noise within both budgets, nothing learned"),
        Method("nr", "NR-PPO", "action", "learned action adversary (NR-MDP), budget eta"),
        Method("atla", "ATLA-PPO", "obs", "learned observation adversary (SA-MDP), budget kappa"),
        Method("nhybrid", "N-HYBRID-PPO", "naive", "one adversary head of size d_s + d_a, split in two"),
        Method("asa", "ASA-PPO", "two_head", "two-head adversary; the action head sees the sampled state perturbation"),
    )
}


def get_method(name: str) -> Method:
    if name not in METHODS:
        from asabench.hints import did_you_mean

        raise ConfigError(f"unknown method '{name}'{did_you_mean(name, METHODS)}; valid methods: {', '.join(METHODS)}")
    return METHODS[name]

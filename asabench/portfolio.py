"""The attack portfolio: one fixed, versioned set of attacks, and its per-seed worst case (issue 42).

A robustness benchmark is only as good as its strongest attack. `asabench robustness --run ID
--eta E --kappa K` evaluates every member of the portfolio below against each seed of a protagonist
at one hybrid budget (eta, kappa) and one observation threat model, stores every member's result
as an ordinary evaluation row, and stores the seed's verdict in the registry's `robustness` table:
the worst member (lowest mean return over the evaluation episodes), its mean, and CVaR10.

Members (`MEMBERS`, in this order; a member perturbing one part only uses that part's budget:
observation members (0, kappa), action members (eta, 0), hybrid members (eta, kappa)):

- random-hybrid, random-obs, random-action: uniform noise within the budget;
- action, obs, naive-hybrid, hybrid: every learned attacker of that kind and budget already trained
  against the seed (`grids.matching_attackers`; the worst of them counts), each evaluated sampling
  its policy (the paper's protocol) and, as `<kind>:mean`, with its mean action;
- co-trained, co-trained:mean: the adversary the run was trained with, where it has one and the
  run's training budget is the portfolio's on the parts it perturbs;
- mad-pgd, critic-pgd, mad-pgd-hybrid, critic-pgd-hybrid: white-box MAD and critic attacks by the
  strong PGD of `whitebox.PORTFOLIO_PGD` (the -hybrid ones add uniform action noise within eta);
- sarsa-obs, sarsa-hybrid: Robust Sarsa (`attacks.sarsa`), the victim's Q learned per seed;
- search-obs, search-action, search-hybrid: the gradient-free search (`attacks.search`),
  optimised per seed, budget and threat model.

A member that cannot be run for a seed (no learned attacker stored, no co-trained adversary, a
budget that differs from the run's own) is recorded as absent, with the reason, never dropped.

The portfolio's definition (`Portfolio.definition`: every member with its settings, the PGD
preset, `SarsaConfig`, `SearchConfig`, the scale and `VERSION`) is hashed (`Portfolio.hash`:
sha256 of its canonical JSON) and the hash is stored with every verdict: a changed member or
setting is a new portfolio, and old verdicts keep their own hash. `scale` shrinks only the
optimisation budgets of Robust Sarsa and the search ('paper': their GPU-sized defaults; 'cpu':
a CPU-sized budget; 'tiny': the tests' size, with smaller Q networks too).

Artefacts (the Sarsa Q function, the search's perturbation policy) are stored under the victim's
run folder, `runs/<run>/portfolio/<artefact>/...npz`, with `<artefact>` = `<family>-<hash of
its settings>`: a rerun (or another portfolio version with the same settings) reuses them, and
their numbers can be re-evaluated. Each records a digest of the victim policy it was optimised
against; one that no longer matches (the run was retrained) is optimised again.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from asabench.attacks import AttackError, get_attack
from asabench.perturbation import THREAT_MODELS

VERSION = "1"
SCALES = ("paper", "cpu", "tiny")
CVAR_ALPHA = 0.1
KEY_RECIPE = 1
"""How optimisation keys are derived from (run, artefact, budget, threat); part of every artefact's hash."""


@dataclass(frozen=True)
class Member:
    name: str
    """The member's name in results (`members` of a verdict)."""
    attack: str
    """The attack kind it evaluates (`attacks.ATTACKS`)."""
    mode: str = "sample"
    """attacker_mode of its evaluations: 'mean' for a learned attacker acting with its mean."""

    @property
    def target(self) -> str:
        return get_attack(self.attack).target if self.attack != "co-trained" else "hybrid"

    @property
    def family(self) -> str:
        return get_attack(self.attack).family


MEMBERS: tuple[Member, ...] = (
    Member("random-hybrid", "random-hybrid"), Member("random-obs", "random-obs"),
    Member("random-action", "random-action"),
    *(Member(f"{a}{suffix}", a, mode) for a in ("action", "obs", "naive-hybrid", "hybrid")
      for suffix, mode in (("", "sample"), (":mean", "mean"))),
    Member("co-trained", "co-trained"), Member("co-trained:mean", "co-trained", "mean"),
    Member("mad-pgd", "mad-pgd"), Member("critic-pgd", "critic-pgd"),
    Member("mad-pgd-hybrid", "mad-pgd-hybrid"), Member("critic-pgd-hybrid", "critic-pgd-hybrid"),
    Member("sarsa-obs", "sarsa-obs"), Member("sarsa-hybrid", "sarsa-hybrid"),
    Member("search-obs", "search-obs"), Member("search-action", "search-action"),
    Member("search-hybrid", "search-hybrid"),
)

# What each scale changes: only the optimisation budgets (tiny: also the Q network, for tests).
SARSA_SCALES: dict[str, dict] = {
    "paper": {},
    "cpu": {"steps": 200_000, "num_envs": 64, "unroll": 32},
    "tiny": {"steps": 128, "num_envs": 8, "unroll": 8, "epochs": 1, "minibatches": 2, "q_hidden": (16, 16),
             "attack_steps": 2, "attack_restarts": 1},
}
SEARCH_SCALES: dict[str, dict] = {
    "paper": {},
    "cpu": {"generations": 24, "population": 32, "episodes_per_candidate": 2, "finalists": 8, "final_episodes": 32},
    "tiny": {"generations": 2, "population": 4, "episodes_per_candidate": 1, "finalists": 2, "final_episodes": 2},
}
LEARNED_SETTINGS = ("every completed attacker of this kind at the member's budget trained against the seed "
                    "(grids.matching_attackers); the one with the lowest mean return counts")


def check_scale(scale: str) -> str:
    if scale not in SCALES:
        raise AttackError(f"unknown portfolio scale '{scale}'; valid: {', '.join(SCALES)}")
    return scale


def sarsa_config(scale: str = "paper"):
    from asabench.attacks.sarsa import SarsaConfig

    return SarsaConfig(**SARSA_SCALES[check_scale(scale)])


def search_config(scale: str = "paper"):
    from asabench.attacks.search import SearchConfig

    return SearchConfig(**SEARCH_SCALES[check_scale(scale)])


def _pgd_preset() -> dict:
    from asabench.attacks.whitebox import PORTFOLIO_PGD

    return dict(PORTFOLIO_PGD)


def _sha(obj) -> str:
    from asabench.registry import canonical_json

    return hashlib.sha256(canonical_json(obj).encode()).hexdigest()


@dataclass(frozen=True)
class Portfolio:
    """The portfolio at one scale; `sarsa`, `search`, `pgd` default to the scale's settings."""

    scale: str = "paper"
    members: tuple[Member, ...] = MEMBERS
    sarsa: object = None
    search: object = None
    pgd: dict | None = field(default=None, hash=False)
    version: str = VERSION

    def __post_init__(self):
        check_scale(self.scale)
        if self.sarsa is None:
            object.__setattr__(self, "sarsa", sarsa_config(self.scale))
        if self.search is None:
            object.__setattr__(self, "search", search_config(self.scale))
        if self.pgd is None:
            object.__setattr__(self, "pgd", _pgd_preset())

    def member_settings(self, m: Member) -> dict:
        fam = m.family
        if fam == "whitebox":
            return {"objective": m.attack.split("-")[0], "search": self.pgd,
                    "action": "uniform within eta" if m.target == "hybrid" else "none"}
        if fam == "sarsa":
            return {"sarsa": asdict(self.sarsa), "key_recipe": KEY_RECIPE}
        if fam == "search":
            return {"search": asdict(self.search), "key_recipe": KEY_RECIPE}
        if fam == "learned":
            return {"attackers": LEARNED_SETTINGS}
        if fam == "co-trained":
            return {"adversary": "the run's own, where its training budget is the member's"}
        return {}

    def definition(self) -> dict:
        """Everything the verdict depends on, as plain JSON values."""
        return {"version": self.version, "scale": self.scale, "cvar_alpha": CVAR_ALPHA,
                "protagonist": "mean action (deterministic); common random numbers per run (evaluation._key_for)",
                "worst": "per seed: the member with the lowest mean return over its episodes",
                "budgets": "obs members (0, kappa), action members (eta, 0), hybrid members (eta, kappa)",
                "members": [{"name": m.name, "attack": m.attack, "mode": m.mode, "target": m.target,
                             "settings": self.member_settings(m)} for m in self.members]}

    def hash(self) -> str:
        """sha256 (hex) of the canonical JSON of `definition()`."""
        return _sha(self.definition())

    def artifact_name(self, attack: str) -> str:
        """The artefact folder of an optimised attack: its family and the hash of its settings
        (sarsa-obs and sarsa-hybrid share one Q function)."""
        fam = get_attack(attack).family
        settings = asdict(self.sarsa) if fam == "sarsa" else asdict(self.search)
        return f"{fam}-{_sha({'family': fam, 'settings': settings, 'key_recipe': KEY_RECIPE})[:12]}"


def portfolio_hash(scale: str = "paper", portfolio: Portfolio | None = None) -> str:
    """The hash stored with every verdict of the portfolio at `scale` (or of `portfolio`)."""
    return (portfolio or Portfolio(scale)).hash()


def member_budget(member: Member, eta: float, kappa: float, run_method: str | None = None) -> tuple[float, float]:
    """The (eta, kappa) a member uses at the portfolio budget (eta, kappa)."""
    target = member.target
    if member.attack == "co-trained" and run_method is not None:
        from asabench import grids

        target = grids.target_of("co-trained", run_method)
    return {"obs": (0.0, kappa), "action": (eta, 0.0)}.get(target, (eta, kappa))


def cell_threat(threat: str, kappa: float) -> str:
    """An action-only cell perturbs no observation: it is the same evaluation under either threat
    model, stored once (as the default)."""
    return threat if kappa > 0 else "multiplicative"


def cvar(returns, alpha: float = CVAR_ALPHA) -> float:
    """Mean of the worst ceil(alpha * n) returns (at least one)."""
    x = np.sort(np.asarray(returns, float))
    if x.size == 0:
        return float("nan")
    return float(x[: max(1, int(math.ceil(alpha * x.size - 1e-9)))].mean())


def check_request(eta: float, kappa: float, threat: str, scale: str = "paper", episodes: int = 20) -> None:
    """The one-line errors of a portfolio request, before anything is read or stored."""
    if threat not in THREAT_MODELS:
        raise AttackError(f"unknown observation threat model '{threat}'; valid: {', '.join(THREAT_MODELS)}")
    for label, v in (("eta", eta), ("kappa", kappa)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and 0.0 < v <= 1.0):
            raise AttackError(f"budget {label}={v:g} is out of range: the portfolio's budgets eta and kappa must both "
                              "lie in (0, 1] (its hybrid members use both)")
    check_scale(scale)
    if int(episodes) <= 0:
        raise AttackError(f"--episodes must be positive (got {episodes})")


# -- artefacts -------------------------------------------------------------------------------------

def policy_digest(state) -> str:
    """A digest of a victim's protagonist (params and normaliser): artefacts name the policy they were optimised against."""
    import jax

    h = hashlib.sha256()
    for x in jax.tree_util.tree_leaves(jax.device_get((state.params, state.stats))):
        a = np.asarray(x)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def _budget_tag(eta: float, kappa: float, threat: str) -> str:
    return f"e{eta:g}-k{kappa:g}-{threat}"


def artifact_path(registry, run_id: str, artifact: str, attack: str, eta: float, kappa: float, threat: str) -> Path:
    """Where an artefact lies: the Q function of a Sarsa artefact is one file per victim; a search's
    perturbation policy one per target, budget and threat model."""
    base = registry.run_dir(run_id) / "portfolio" / artifact
    if artifact.startswith("sarsa-"):
        return base / "q.npz"
    return base / f"{get_attack(attack).target}-{_budget_tag(eta, kappa, threat)}.npz"


def _key(run_id: str, artifact: str, tag: str):
    import jax

    digest = hashlib.sha256(f"{run_id}:{artifact}:{tag}:{KEY_RECIPE}".encode()).digest()
    return jax.random.PRNGKey(int.from_bytes(digest[:4], "little"))


def _save_npz(path: Path, arrays: dict, meta: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, __meta__=np.asarray(json.dumps(meta, sort_keys=True)), **{k: np.asarray(v) for k, v in arrays.items()})
    tmp.replace(path)  # whole or not there


def _load_npz(path: Path) -> tuple[dict, dict]:
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files if k != "__meta__"}
            meta = json.loads(str(f["__meta__"]))
    except (OSError, ValueError, KeyError) as e:
        raise AttackError(f"artefact {path} cannot be read ({type(e).__name__}); remove it and rerun "
                          "asabench robustness to optimise it again") from None
    return arrays, meta


def _flat(tree) -> dict:
    import jax

    return {jax.tree_util.keystr(p): np.asarray(x) for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]}


def _unflat(template, arrays: dict):
    import jax
    import jax.numpy as jnp

    paths, treedef = jax.tree_util.tree_flatten_with_path(template)
    return jax.tree_util.tree_unflatten(treedef, [jnp.asarray(arrays[jax.tree_util.keystr(p)]) for p, _ in paths])


def _q_template(hidden, d_s: int, d_a: int):
    import jax
    import jax.numpy as jnp

    from asabench.attacks.sarsa import q_network
    from asabench.normalizer import init_stats

    return jax.eval_shape(lambda: {"params": q_network(tuple(hidden)).init(jax.random.PRNGKey(0), jnp.zeros((d_s + d_a,))),
                                   "stats": init_stats(d_s), "scale": jnp.zeros((), jnp.float32)})


def _sarsa_from_meta(meta: dict):
    from asabench.attacks.sarsa import SarsaConfig

    values = dict(meta["settings"])
    values["q_hidden"] = tuple(values["q_hidden"])
    return SarsaConfig(**values)


def load_artifact_adversary(registry, cell, protagonist, prot_state):
    """-> (adversary network, PlayerState) of an optimised attack's evaluation cell."""
    from asabench.attacks import search as search_mod
    from asabench.attacks.sarsa import SarsaAdversary, sarsa_state

    kind = get_attack(cell.attack)
    path = artifact_path(registry, cell.run_id, cell.artifact, cell.attack, cell.eta, cell.kappa, cell.threat)
    if not path.is_file():
        raise AttackError(f"no artefact {cell.artifact} of '{cell.attack}' for run {cell.run_id} at eta={cell.eta:g} "
                          f"kappa={cell.kappa:g} ({path}); asabench robustness (or asabench eval --attack "
                          f"{cell.attack}) optimises it")
    arrays, meta = _load_npz(path)
    if meta.get("victim") != policy_digest(prot_state):
        raise AttackError(f"artefact {path} was optimised against another policy of run {cell.run_id} (retrained "
                          "since); rerun asabench robustness to optimise it again")
    if kind.family == "sarsa":
        d_s, d_a = protagonist.obs_size, protagonist.action_size
        cfg = _sarsa_from_meta(meta)
        q = _unflat(_q_template(cfg.q_hidden, d_s, d_a), arrays)
        net = SarsaAdversary.from_config(protagonist, kind.target, cfg, threat=cell.threat)
        return net, sarsa_state(q, prot_state, cell.eta, cell.kappa)
    net = search_mod.SearchAdversary(kind.target, protagonist.obs_size, protagonist.action_size)
    return net, search_mod.from_arrays(arrays)


@dataclass
class Victim:
    """One seed of a protagonist, loaded."""

    run_id: str
    run: dict
    cfg: object
    policy: dict
    desc: dict

    @property
    def protagonist(self):
        from asabench.networks import Protagonist

        return Protagonist(self.desc["obs_size"], self.desc["action_size"], self.cfg.policy_hidden_layer_sizes,
                           self.cfg.value_hidden_layer_sizes)

    @property
    def state(self):
        from asabench.ppo import PlayerState

        p = self.policy["protagonist"]
        return PlayerState(p["params"], None, p["stats"])

    @property
    def env(self):
        from asabench.evaluation import _grid_env

        c = self.cfg
        return _grid_env(c.env, c.impl, c.action_repeat, c.episode_length)


def ensure_artifact(registry, victim: Victim, portfolio: Portfolio, attack: str, eta: float, kappa: float,
                    threat: str, *, force: bool = False, log=print) -> str:
    """Optimise an attack of family sarsa or search against `victim` unless a matching artefact is
    stored (`force`: again). -> the artefact's name (an evaluation cell's `artifact`)."""
    import time

    import jax

    from asabench import precision, provenance

    kind = get_attack(attack)
    artifact = portfolio.artifact_name(attack)
    path = artifact_path(registry, victim.run_id, artifact, attack, eta, kappa, threat)
    digest = policy_digest(victim.state)
    if path.is_file() and not force:
        try:
            _, meta = _load_npz(path)
            if meta.get("victim") == digest:
                return artifact
        except AttackError:
            pass  # unreadable: optimised again below
        log(f"{victim.run_id}: artefact {path.name} of {artifact} is stale or unreadable; optimising it again")
    t0 = time.time()
    meta = {"artifact": artifact, "victim": digest, "run_id": victim.run_id, "code_version": provenance.code_version(),
            "device": provenance.device_description()}
    with precision.scoped(victim.cfg.matmul_precision):
        if kind.family == "sarsa":
            from asabench.attacks.sarsa import train_sarsa

            cfg = portfolio.sarsa
            q, diag = train_sarsa(victim.env, victim.protagonist, victim.state, _key(victim.run_id, artifact, "q"),
                                  cfg, victim.cfg.discounting)
            q = jax.device_get(q)
            meta.update(settings=asdict(cfg), td_loss_last=float(np.asarray(diag["td_loss"])[-1]),
                        explained_variance_last=float(np.asarray(diag["explained_variance"])[-1]))
            arrays = _flat(q)
            what = f"Robust Sarsa Q ({cfg.steps:,} steps)"
        elif kind.family == "search":
            from asabench.attacks.search import search_attack, to_arrays

            cfg = portfolio.search
            tag = f"{kind.target}-{_budget_tag(eta, kappa, threat)}"
            state, diag = search_attack(victim.env, victim.protagonist, victim.state, eta, kappa, kind.target,
                                        _key(victim.run_id, artifact, tag), cfg,
                                        normalize_observations=victim.cfg.normalize_observations, threat=threat)
            arrays = {k: np.asarray(v) for k, v in jax.device_get(to_arrays(state)).items()}
            meta.update(settings=asdict(cfg), target=kind.target, eta=eta, kappa=kappa, threat=threat,
                        selected_return=float(diag["selected_return"]), episodes=int(diag["episodes"]))
            what = f"search {kind.target} ({cfg.episodes:,} episodes)"
        else:
            raise AttackError(f"attack '{attack}' needs no optimisation step")
    meta["seconds"] = round(time.time() - t0, 2)
    _save_npz(path, arrays, meta)
    at = "" if kind.family == "sarsa" else f" at eta={eta:g} kappa={kappa:g}"  # Q is learned on clean rollouts
    log(f"{victim.run_id}: optimised {what}{at} in {time.time() - t0:.1f}s")
    return artifact


# -- the runner ------------------------------------------------------------------------------------

def load_victims(registry, runs: list[str]) -> list[Victim]:
    """Every protagonist seed named by `runs` (ids, prefixes, seed-group prefixes), each checked to
    be a completed protagonist whose final policy loads, before any work is done."""
    from asabench import runner
    from asabench.evaluation import require_completed

    out = []
    for rid in dict.fromkeys(r for name in runs for r in registry.resolve_group(name, kind="train")):
        run = registry.get_run(rid)
        if run["kind"] != "train":
            raise AttackError(f"run {rid} is an attacker; the portfolio attacks a protagonist (a 'train' run)")
        require_completed(run, registry=registry)
        cfg, policy, desc = runner.load_policy(registry, rid)
        out.append(Victim(rid, run, cfg, policy, desc))
    return out


@dataclass
class Planned:
    member: Member
    cells: list = field(default_factory=list)
    absent: str | None = None


def _plan_member(registry, victim: Victim, portfolio: Portfolio, m: Member, eta: float, kappa: float, threat: str,
                 episodes: int, attackers_ok: Callable[[str], str | None]) -> Planned:
    from asabench import grids
    from asabench.evaluation import EvalCell
    from asabench.methods import get_method

    e, k = member_budget(m, eta, kappa, victim.run["method"])
    base = dict(episodes=episodes, threat=cell_threat(threat, k), attacker_mode=m.mode)
    fam = m.family
    if fam == "learned":
        found = grids.matching_attackers(registry, victim.run_id, m.attack, e, k)
        usable = [a for a in found if attackers_ok(a) is None]
        if not usable:
            why = (f"no completed '{m.attack}' attacker at eta={e:g} kappa={k:g} against the run "
                   "(asabench attack trains one)") if not found else \
                f"its '{m.attack}' attacker(s) cannot be loaded: {attackers_ok(found[-1])}"
            return Planned(m, absent=why)
        return Planned(m, [EvalCell(victim.run_id, m.attack, e, k, a, **base) for a in usable])
    if fam == "co-trained":
        method = get_method(victim.run["method"])
        if not method.learned:
            return Planned(m, absent=f"{method.label} has no learned co-trained adversary")
        te, tk = float(victim.run["eta"] or 0.0), float(victim.run["kappa"] or 0.0)
        if (abs(te - e) > 1e-9 and method.perturbs_action) or (abs(tk - k) > 1e-9 and method.perturbs_observation):
            return Planned(m, absent=f"the run was trained at eta={te:g} kappa={tk:g}, not at the member's "
                                     f"eta={e:g} kappa={k:g}")
        return Planned(m, [EvalCell(victim.run_id, "co-trained", e, k, **base)])
    return Planned(m, [EvalCell(victim.run_id, m.attack, e, k, **base)])


def verdict(registry, victim: Victim, planned: list[Planned], eval_ids: dict) -> dict:
    """The seed's row: every member's result (or why it is absent), the worst, its CVaR10."""
    from asabench.registry import make_eval_id

    members = {}
    for p in planned:
        if p.absent is not None:
            members[p.member.name] = {"absent": p.absent}
            continue
        results = []
        for cell in p.cells:
            row = registry.get_evaluation(eval_ids.get(cell, make_eval_id(cell.spec())))
            if row is None:
                continue
            results.append((row["mean"], cell, row))
        if not results:
            members[p.member.name] = {"absent": "its evaluation is not in the registry"}
            continue
        mean, cell, row = min(results, key=lambda t: t[0])
        entry = {"mean": float(mean), "std": float(row["std"]), "returns": [float(x) for x in row["returns"]],
                 "eval_id": row["eval_id"], "attack": cell.attack, "eta": cell.eta, "kappa": cell.kappa}
        if cell.attacker:
            entry["attacker"] = cell.attacker
        if len(results) > 1:
            entry["others"] = sorted(r["eval_id"] for _, c, r in results if r["eval_id"] != row["eval_id"])
        if row.get("diverged"):
            entry["diverged"] = int(row["diverged"])
        members[p.member.name] = entry
    present = [(name, e) for name, e in members.items() if "absent" not in e]
    if not present:
        raise AttackError(f"no portfolio member could be evaluated against {victim.run_id}")
    worst_name, worst = min(present, key=lambda t: t[1]["mean"])  # ties: the first in portfolio order
    return {"members": members, "worst_attack": worst_name, "worst_mean": worst["mean"],
            "cvar10": min(cvar(e["returns"]) for _, e in present)}


class NoProgress:
    def stage(self, description: str, total: int) -> None:
        pass

    def advance(self, n: int = 1) -> None:
        pass


def run_portfolio(registry, runs: list[str], eta: float, kappa: float, *, threat: str = "multiplicative",
                  episodes: int = 20, scale: str = "paper", force: bool = False, log=print, progress=None,
                  portfolio: Portfolio | None = None, victims: list[Victim] | None = None) -> list[dict]:
    """Run the portfolio against every seed `runs` names and store each seed's verdict.

    -> the stored robustness rows, in seed order. `force`: optimise and evaluate again rather than
    reuse stored artefacts and evaluations. `progress`: an object with stage(description, total)
    and advance(n) (the CLI's bar). `victims`: `load_victims(registry, runs)`, where the caller has them."""
    from asabench import interrupt, provenance
    from asabench.evaluation import PolicyCache, check_cell, evaluate_cells, require_completed

    eta, kappa = float(eta), float(kappa)
    check_request(eta, kappa, threat, scale, episodes)
    portfolio = portfolio or Portfolio(scale)
    progress = progress or NoProgress()
    victims = victims if victims is not None else load_victims(registry, runs)
    policies = PolicyCache(registry)

    def attacker_problem(attacker: str) -> str | None:
        try:
            require_completed(registry.get_run(attacker), "attacker", registry)
            policies.get(attacker)
        except Exception as e:  # noqa: BLE001 - a member that cannot load is absent, with the reason
            return " ".join(str(e).split()) or type(e).__name__
        return None

    plans = {v.run_id: [_plan_member(registry, v, portfolio, m, eta, kappa, threat, episodes, attacker_problem)
                        for m in portfolio.members] for v in victims}
    todo = [(v, p, c) for v in victims for p in plans[v.run_id] if p.absent is None for c in p.cells
            if get_attack(c.attack).family in ("sarsa", "search")]
    needed = {}
    for v, p, c in todo:  # sarsa-obs and sarsa-hybrid share one Q
        needed.setdefault((v.run_id, portfolio.artifact_name(c.attack),
                           artifact_path(registry, v.run_id, portfolio.artifact_name(c.attack), c.attack, c.eta,
                                         c.kappa, c.threat)), (v, c))
    progress.stage("optimising attacks (Robust Sarsa, search)", len(needed))
    for v, p, c in todo:  # every other bad input is refused before minutes of optimising
        check_cell(replace(c, artifact="pending"))
    for v, c in needed.values():
        # A stop acts between artefacts, never inside their tracing or compiling (interrupt.deferred).
        with interrupt.deferred():
            ensure_artifact(registry, v, portfolio, c.attack, c.eta, c.kappa, c.threat, force=force, log=log)
        progress.advance(1)
    for v, p, c in todo:
        p.cells[p.cells.index(c)] = replace(c, artifact=portfolio.artifact_name(c.attack))
    cells = [c for v in victims for p in plans[v.run_id] if p.absent is None for c in p.cells]
    progress.stage("evaluating members", len(cells))
    if not force:  # stored ones count as done
        progress.advance(sum(registry.has_evaluation(c.spec()) for c in cells))
    ids = evaluate_cells(registry, cells, force=force, log=log, on_cells=progress.advance)
    eval_ids = dict(zip(cells, ids))
    rows, phash = [], portfolio.hash()
    for v in victims:
        row = {"run_id": v.run_id, "eta": eta, "kappa": kappa, "threat": threat, "portfolio": phash,
               "version": portfolio.version, "scale": portfolio.scale, "episodes": int(episodes),
               "code_version": provenance.code_version(), "device": provenance.device_description(),
               **verdict(registry, v, plans[v.run_id], eval_ids)}
        registry.put_robustness(row)
        rows.append(registry.get_robustness(v.run_id, eta, kappa, threat, phash, episodes))
    return rows


def member_names() -> list[str]:
    return [m.name for m in MEMBERS]


__all__ = ["VERSION", "SCALES", "MEMBERS", "Member", "Portfolio", "portfolio_hash", "run_portfolio", "cvar",
           "check_request", "ensure_artifact", "load_artifact_adversary", "artifact_path"]

"""Typed, frozen training configuration; TOML files and `key=value` overrides; validation.

A config is built once, by `resolve`, in this order: the dataclass defaults (the paper's Table 1),
the task's defaults (Table 1's environment-specific column), a TOML file, then `key=value`
overrides. It is never mutated afterwards. Keys use brax PPO's names where brax has one, so a
brax config carries over.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Mapping


class ConfigError(ValueError):
    """A configuration problem, reported to the user as one line."""


@dataclass(frozen=True)
class TrainConfig:
    """Everything that defines one training run (apart from its seed)."""

    env: str = "PendulumSwingup"
    """MuJoCo Playground DM Control Suite task name, e.g. PendulumSwingup, FingerSpin, CheetahRun."""
    method: str = "ppo"
    """Training method: ppo, na, nr, atla, nhybrid, asa (see `asabench.methods`)."""
    eta: float = 0.0
    """Action-perturbation budget: the env receives clip(a + eta * a_bar_a, -1, 1)."""
    kappa: float = 0.0
    """Observation-perturbation budget: the protagonist sees s * (1 + kappa * a_bar_s)."""
    num_timesteps: int = 200_000_000
    """Environment steps to train for, counting every rollout of both players (after action repeat)."""
    impl: str = "jax"
    """MJX implementation passed to Playground: 'jax' (works everywhere) or 'warp' (GPU, needs warp-lang)."""
    episode_length: int = 1000
    """Episode length in environment steps; reaching it is a truncation, never a termination."""
    action_repeat: int = 1
    """Environment steps per agent step; rewards over the repeated steps are summed."""
    num_envs: int = 2048
    """Parallel environments in each rollout."""
    batch_size: int = 1024
    """Trajectories (of unroll_length steps) per minibatch."""
    unroll_length: int = 25
    """Agent steps per trajectory segment."""
    num_minibatches: int = 32
    """Minibatches per epoch; one iteration collects batch_size * num_minibatches trajectories."""
    num_updates_per_batch: int = 4
    """PPO epochs over the collected batch."""
    discounting: float = 0.995
    """Discount factor gamma."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    learning_rate: float = 1e-3
    """Adam learning rate, for both players."""
    entropy_cost: float = 1e-2
    """Entropy bonus coefficient."""
    vf_cost: float = 0.5
    """Value-loss coefficient: loss += vf_cost * mean((V - target)^2)."""
    clipping_epsilon: float = 0.3
    """PPO ratio clip (brax's default)."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip."""
    normalize_observations: bool = True
    """Normalise each player's observations by running mean and std."""
    normalize_advantage: bool = True
    """Normalise advantages per minibatch (brax's default)."""
    reward_scaling: float = 1.0
    """Multiplier on rewards for learning. DM Control's lie in [0, 1] per physics step, as the paper
    asks, so 1.0; an agent step sums its action_repeat physics steps' rewards (as brax does)."""
    policy_hidden_layer_sizes: tuple[int, ...] = (256, 256)
    """Protagonist policy MLP (tanh activations)."""
    value_hidden_layer_sizes: tuple[int, ...] = (256, 256)
    """Value MLPs of both players."""
    adversary_hidden_layer_sizes: tuple[int, ...] = (256, 256)
    """Adversary policy trunk."""
    protagonist_phase: int = 1
    """Alternating schedule: iterations in which only the protagonist learns..."""
    adversary_phase: int = 1
    """...followed by iterations in which only the adversary learns. Methods without a learned
    adversary spend every iteration on the protagonist."""
    num_evals: int = 10
    """Clean evaluations during training (for the learning curves), evenly spaced, plus one at the start."""
    num_eval_envs: int = 32
    """Episodes per evaluation during training (full length, deterministic policy)."""
    checkpoint_every: int = 20
    """Save a checkpoint every this many iterations (and always at the end)."""
    entropy_estimator: str = "gaussian"
    """The entropy in both players' bonus. 'gaussian': the unsquashed Gaussian's, which grows without
    bound with the scale and so pulls toward saturated outputs. 'tanh': brax's sampled estimate for
    the tanh-squashed policy (bounded by log 2 per dimension); at paper scale it trained PPO,
    N-HYBRID-PPO and ASA-PPO worse (results/reference/stability-h200/, README design notes)."""
    adversary_head_reduction: str = "mean"
    """How ASA-PPO's two-head adversary combines its heads' log-probabilities and entropies: 'mean',
    the paper's Eqs. 20-21, or 'sum', the joint policy's exact log-probability. The mean halves the
    PPO log-ratio, so the clip bounds the joint ratio about twice as loosely as for any other
    adversary (issue 43's ablation). Other adversaries have one head and ignore it."""
    matmul_precision: str = "highest"
    """jax_default_matmul_precision. 'highest' is full float32: TF32 breaks Playground training."""
    frozen_protagonist: str = ""
    """Run id of a frozen victim: set by `asabench attack`, where only the adversary learns."""
    victim_action: str = "sample"
    """How an attacker's frozen victim acts while the attacker trains: 'sample' draws from its
    policy, as in its own training (every stored attacker); 'mean' takes its mean action, as every
    evaluation has it act. Attackers only (`asabench attack --set victim_action=mean`, or a suite's
    [attack.train])."""

    # -- derived quantities (not stored, recomputed) --
    @property
    def env_steps_per_iteration(self) -> int:
        return self.batch_size * self.num_minibatches * self.unroll_length * self.action_repeat

    @property
    def num_iterations(self) -> int:
        return max(1, -(-self.num_timesteps // self.env_steps_per_iteration))

    @property
    def num_unrolls(self) -> int:
        return self.batch_size * self.num_minibatches // self.num_envs

    @property
    def episode_steps(self) -> int:
        """Agent steps in one episode."""
        return -(-self.episode_length // self.action_repeat)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    def hash(self) -> str:
        # Keys added after runs were stored are left out at those runs' value, as in run ids: an
        # attacker names its victims by this hash, so otherwise a later attack (or a suite looking
        # for its attackers) against an older victim would find none of the attackers it has.
        from asabench.registry import identifying

        blob = json.dumps(identifying(self.to_dict()), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:12]


FIELD_NAMES = tuple(f.name for f in fields(TrainConfig))
_FIELDS = {f.name: f for f in fields(TrainConfig)}


def _coerce(name: str, value: Any) -> Any:
    """Parse a value (possibly a string from --set) into the field's type."""
    default = _FIELDS[name].default
    kind = type(default)
    try:
        if kind is bool:
            if isinstance(value, str):
                low = value.strip().lower()
                if low in ("1", "true", "yes", "on"):
                    return True
                if low in ("0", "false", "no", "off"):
                    return False
                raise ValueError(value)
            if type(value).__name__ not in ("bool", "bool_"):  # bool(2) is True: a number is a mistake here
                raise ValueError(value)
            return bool(value)
        if isinstance(value, bool):  # TOML's `num_envs = true` would otherwise train with 1
            raise ValueError(value)
        if kind is int:
            return _whole(value)
        if kind is float:
            return float(value)
        if kind is tuple:
            if isinstance(value, str):
                parts = value.replace("(", "").replace(")", "").replace("[", "").replace("]", "").split(",")
                if any(not v.strip() for v in parts) and value.strip() not in ("", "()", "[]"):
                    raise ValueError(value)  # "32,,32": a missing layer, not two
                value = [v for v in parts if v.strip()]
            return tuple(_whole(v) for v in value)
        return str(value)
    except (TypeError, ValueError, OverflowError):  # OverflowError: int(float('inf'))
        shown = value if not isinstance(value, list) or len(value) != 1 else value[0]
        raise ConfigError(f"config key '{name}' expects {_EXPECTS.get(kind, kind.__name__)}, got {shown!r}"
                          f" (e.g. {name}={_example(name)})") from None


_EXPECTS = {tuple: "a comma-separated list of whole numbers", int: "a whole number", float: "a number",
            bool: "true or false", str: "text"}


def _example(name: str) -> str:
    default = _FIELDS[name].default
    if isinstance(default, tuple):  # --set's syntax; a TOML file writes the list, [256, 256]
        return ",".join(str(v) for v in default) or "256,256"
    if isinstance(default, bool):
        return "true" if not default else "false"
    return str(default)


def _whole(value: Any) -> int:
    """An int from an int, a whole float or their text; 32.7 or True is an error, not 32 or 1."""
    if isinstance(value, bool):
        raise ValueError(value)
    f = float(value)
    if f != int(f):
        raise ValueError(value)
    return int(f)


def unknown_key_error(key: str) -> ConfigError:
    from asabench.hints import did_you_mean

    return ConfigError(f"unknown config key '{key}'{did_you_mean(key, FIELD_NAMES, n=3)}; "
                       f"valid keys: {', '.join(FIELD_NAMES)}")


INTERNAL_KEYS = ("frozen_protagonist",)
"""Keys that commands set themselves; a user who sets one gets an error naming the command."""


def with_options(overrides: dict[str, Any], **options: Any) -> dict[str, Any]:
    """`overrides` plus the command-line options the user gave (None: not given). An option and a
    --set of the same key must agree, so that neither silently wins."""
    out = dict(overrides)
    for key, value in options.items():
        if value is None:
            continue
        if key in out and _coerce(key, out[key]) != _coerce(key, value):
            flag = {"num_timesteps": "steps"}.get(key, key).replace("_", "-")
            shown = f"{value:g}" if isinstance(value, float) else value
            raise ConfigError(f"--{flag} {shown} and --set {key}={out[key]} disagree; give one of them")
        out[key] = value
    return out


def parse_overrides(items: list[str] | None) -> dict[str, str]:
    """`["a=1", "b=x"]` -> `{"a": "1", "b": "x"}`, rejecting malformed items and unknown keys."""
    out: dict[str, str] = {}
    for item in items or []:
        if "=" not in item:
            raise ConfigError(f"--set expects key=value, got '{item}'")
        key, value = item.split("=", 1)
        key = key.strip()
        if key not in _FIELDS:
            raise unknown_key_error(key)
        if key in out and out[key] != value.strip():  # as an option and a --set: neither silently wins
            raise ConfigError(f"--set {key}={out[key]} and --set {key}={value.strip()} disagree; give one of them")
        out[key] = value.strip()
    return out


def read_toml(path: str | Path, what: str = "config file", hint: str = "", error=ConfigError) -> dict[str, Any]:
    """Parse a TOML file, or raise `error` with one line naming the file and the problem."""
    p = Path(path)
    if p.is_dir():
        raise error(f"{what} '{p}' is a directory; name a .toml file in it{hint}")
    if not p.is_file():
        raise error(f"{what} '{p}' does not exist{hint}")
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError as e:
        raise error(f"{what} '{p}' is not UTF-8 text (byte {e.start}); TOML files must be UTF-8") from None
    except tomllib.TOMLDecodeError as e:
        raise error(f"{what} '{p}' is not valid TOML: {e}") from None


SUITE_SECTIONS = ("suite", "methods", "attack", "eval")
"""The sections a suite file holds beside [train]; `train --config SUITE` reads its [train]."""


def load_toml(path: str | Path) -> dict[str, Any]:
    data = read_toml(path)
    # Allow either a flat table or a [train] section (a suite file's, whose other sections are the
    # suite's business); beside [train], anything else is a typo (a misspelt key or a [trian]
    # section) that would otherwise be ignored without a word.
    section = isinstance(data.get("train"), dict)
    if section:
        others = [k for k in data if k not in ("train",) + SUITE_SECTIONS]
        if others:
            raise ConfigError(f"config file '{path}' has {', '.join(repr(k) for k in others)} outside its [train] "
                              "section; put every key under [train] (or drop the section header)")
        data = data["train"]
    for key in data:
        if isinstance(data[key], dict):  # a table: [trian] for [train], or a suite's per-task [train.X]
            from asabench.hints import did_you_mean

            if section:
                raise ConfigError(f"config file '{path}' has a table [train.{key}]: a suite's per-task table, which "
                                  "`asabench sweep` applies; --config reads only the keys directly under [train]")
            raise ConfigError(f"config file '{path}' has a table [{key}]{did_you_mean(key, ('train',), n=1)}; "
                              "a config file holds keys at its top level or under [train]")
        if key not in _FIELDS:
            raise unknown_key_error(key)
    return data


def resolve(overrides: Mapping[str, Any] | None = None, file: str | Path | None = None) -> TrainConfig:
    """Build a validated config: defaults < task defaults < file < overrides."""
    from asabench import tasks

    layered: dict[str, Any] = {}
    if file is not None:
        layered.update(load_toml(file))
    for key, value in (overrides or {}).items():
        if key not in _FIELDS:
            raise unknown_key_error(key)
        if value is not None:
            layered[key] = value
    for key in INTERNAL_KEYS:
        if layered.get(key):
            raise ConfigError(f"config key '{key}' is set by `asabench attack`, not by hand; "
                              "train an attacker with asabench attack")
    env = str(layered.get("env", TrainConfig.env))
    tasks.check_task(env)
    values: dict[str, Any] = dict(tasks.task_defaults(env))
    values.update(layered)
    cfg = TrainConfig(**{k: _coerce(k, v) for k, v in values.items()})
    validate(cfg)
    require_budgets(cfg)
    return cfg


def require_budgets(cfg: TrainConfig) -> None:
    """A new run of a perturbing method needs its budgets: at zero the adversary is a no-op and the
    run would be plain PPO under another label. (Not part of `validate`, so that runs stored before
    this check still load.)"""
    from asabench import methods

    method = methods.get_method(cfg.method)
    if method.perturbs_action and cfg.eta <= 0:
        raise ConfigError(f"method '{cfg.method}' perturbs actions, so it needs a positive budget eta (e.g. --eta 0.05)")
    if method.perturbs_observation and cfg.kappa <= 0:
        raise ConfigError(f"method '{cfg.method}' perturbs observations, so it needs a positive budget kappa (e.g. --kappa 0.05)")


def from_dict(d: Mapping[str, Any]) -> TrainConfig:
    """Rebuild a stored config exactly (no task defaults re-applied)."""
    for key in d:
        if key not in _FIELDS:
            raise unknown_key_error(key)
    cfg = TrainConfig(**{k: _coerce(k, v) for k, v in d.items()})
    validate(cfg)
    return cfg


MAX_INT = 10**15
MATMUL_PRECISIONS = ("highest", "high", "default", "float32", "tensorfloat32", "bfloat16")
ENTROPY_ESTIMATORS = ("gaussian", "tanh")
VICTIM_ACTIONS = ("sample", "mean")
HEAD_REDUCTIONS = ("mean", "sum")  # networks.HEAD_REDUCTIONS; config imports no JAX


def validate(cfg: TrainConfig) -> None:
    from asabench import methods, tasks

    tasks.check_task(cfg.env)
    method = methods.get_method(cfg.method)
    for f in fields(cfg):  # a NaN passes every range check below (each comparison is False)
        v = getattr(cfg, f.name)
        if isinstance(v, float) and not math.isfinite(v):
            raise ConfigError(f"config key '{f.name}' must be a finite number (got {v})")
        # the registry stores ints as SQLite's 64-bit INTEGER; far below that, a run would never end
        if isinstance(v, int) and not isinstance(v, bool) and v > MAX_INT:
            raise ConfigError(f"config key '{f.name}' is too large (got {v:.3g}; at most {MAX_INT:.0e})")
    for name in ("eta", "kappa"):
        v = getattr(cfg, name)
        if not (0.0 <= v <= 1.0):
            raise ConfigError(f"budget {name}={v} is out of range; budgets must lie in [0, 1]")
    if cfg.eta > 0 and not method.perturbs_action:
        raise ConfigError(f"method '{cfg.method}' does not perturb actions, so eta must be 0 (got {cfg.eta})")
    if cfg.kappa > 0 and not method.perturbs_observation:
        raise ConfigError(f"method '{cfg.method}' does not perturb observations, so kappa must be 0 (got {cfg.kappa})")
    positive = ("num_timesteps", "episode_length", "action_repeat", "num_envs", "batch_size",
                "unroll_length", "num_minibatches", "num_updates_per_batch", "num_eval_envs",
                "checkpoint_every", "protagonist_phase")
    for name in positive:
        if getattr(cfg, name) <= 0:
            raise ConfigError(f"config key '{name}' must be positive (got {getattr(cfg, name)})")
    if cfg.adversary_phase < 0 or cfg.num_evals < 0:
        raise ConfigError("adversary_phase and num_evals must be >= 0")
    if (cfg.batch_size * cfg.num_minibatches) % cfg.num_envs:
        raise ConfigError(
            f"batch_size * num_minibatches ({cfg.batch_size * cfg.num_minibatches}) must be a multiple of num_envs ({cfg.num_envs})"
        )
    if not (0.0 < cfg.discounting <= 1.0) or not (0.0 <= cfg.gae_lambda <= 1.0):
        raise ConfigError("discounting must be in (0, 1] and gae_lambda in [0, 1]")
    if cfg.learning_rate <= 0:
        raise ConfigError(f"learning_rate must be positive (got {cfg.learning_rate})")
    if not (0.0 < cfg.clipping_epsilon <= 1.0):
        raise ConfigError(f"clipping_epsilon must be in (0, 1] (got {cfg.clipping_epsilon})")
    for name in ("vf_cost", "max_grad_norm", "reward_scaling"):
        if getattr(cfg, name) <= 0:
            raise ConfigError(f"config key '{name}' must be positive (got {getattr(cfg, name)})")
    if cfg.entropy_cost < 0:
        raise ConfigError(f"entropy_cost must be >= 0 (got {cfg.entropy_cost})")
    if cfg.impl not in ("jax", "warp"):
        raise ConfigError(f"impl must be 'jax' or 'warp' (got '{cfg.impl}')")
    if cfg.matmul_precision not in MATMUL_PRECISIONS:
        raise ConfigError(f"matmul_precision '{cfg.matmul_precision}' is not one of {', '.join(MATMUL_PRECISIONS)}")
    if cfg.entropy_estimator not in ENTROPY_ESTIMATORS:
        raise ConfigError(f"entropy_estimator '{cfg.entropy_estimator}' is not one of {', '.join(ENTROPY_ESTIMATORS)}")
    if cfg.adversary_head_reduction not in HEAD_REDUCTIONS:
        raise ConfigError(f"adversary_head_reduction '{cfg.adversary_head_reduction}' is not one of "
                          f"{', '.join(HEAD_REDUCTIONS)}")
    if cfg.victim_action not in VICTIM_ACTIONS:
        raise ConfigError(f"victim_action '{cfg.victim_action}' is not one of {', '.join(VICTIM_ACTIONS)}")
    if cfg.victim_action != "sample" and not cfg.frozen_protagonist:
        raise ConfigError("victim_action applies only to attackers (asabench attack), whose victim is frozen; "
                          "a protagonist in training always samples")
    for name in ("policy_hidden_layer_sizes", "value_hidden_layer_sizes", "adversary_hidden_layer_sizes"):
        if not getattr(cfg, name) or min(getattr(cfg, name)) <= 0:
            raise ConfigError(f"config key '{name}' must be a non-empty list of positive sizes")


def parse_seeds(text: str) -> list[int]:
    """'0-4' -> [0..4]; '0,2,5' -> [0, 2, 5]; '3' -> [3]."""
    seeds: list[int] = []
    try:
        for part in str(text).split(","):
            part = part.strip()
            if "-" in part:
                lo, hi = part.split("-", 1)
                lo_i, hi_i = int(lo), int(hi)
                if hi_i < lo_i:
                    raise ValueError
                seeds.extend(range(lo_i, hi_i + 1))
            elif part:
                seeds.append(int(part))
    except ValueError:
        raise ConfigError(f"--seeds expects a range like 0-4 or a list like 0,2,5 (got '{text}')") from None
    if not seeds or min(seeds) < 0 or len(set(seeds)) != len(seeds):
        raise ConfigError(f"--seeds must name distinct non-negative seeds (got '{text}')")
    return seeds


def field_docs() -> dict[str, str]:
    """The docstring of each config field (parsed from the source), for `asabench config`."""
    import ast
    import inspect

    src = inspect.getsource(TrainConfig)
    tree = ast.parse(src)
    docs: dict[str, str] = {}
    body = tree.body[0].body  # type: ignore[attr-defined]
    for node, nxt in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant):
            docs[node.target.id] = " ".join(str(nxt.value.value).split())  # type: ignore[attr-defined]
    return docs


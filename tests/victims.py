"""A trained CartpoleBalance victim shared by the attack tests, trained once per machine.

The attack tests must show that each attack hurts a policy that does something, more than noise
of the same budget does: an untrained victim is hurt by almost anything. Training one takes a
minute or two on the 2-core CPU, so the policy is stored under the test cache (keyed by its
config and this file's training recipe) and every later test process loads it. A lock keeps two
xdist workers from training it twice.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import pickle
from pathlib import Path

from asabench import learning_check

SEED = 0
STEPS = 600_000  # the learning test's seeds pass 220 of 250 by about 4e5 steps
CONFIG = {**learning_check.CONFIG, "num_timesteps": STEPS}
RECIPE = 1  # bump when the training below changes, so a stale stored victim is not reused


def _cache_dir() -> Path:
    base = os.environ.get("ASABENCH_TEST_VICTIMS",
                          str(Path.home() / ".cache" / "asabench" / "test-victims"))
    return Path(base)


def trained_cartpole_victim():
    """-> (config, trainer, protagonist PlayerState of one seed, its clean return).

    The protagonist is a plain PPO policy of CartpoleBalance; `trainer.env`, `trainer.protagonist`
    and the state are everything a `Game` needs to attack it.
    """
    import jax

    from asabench import config, trainer

    cfg = config.resolve(CONFIG)
    tr = trainer.make_train(cfg)
    digest = hashlib.sha256(json.dumps([cfg.to_dict(), SEED, RECIPE, jax.__version__],
                                       sort_keys=True).encode()).hexdigest()[:16]
    path = _cache_dir() / f"cartpole-ppo-{digest}.pkl"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if path.exists():
            with open(path, "rb") as f:
                prot, clean = pickle.load(f)
        else:
            state = tr.init_seeds(trainer.seed_keys([SEED]))
            for i in range(cfg.num_iterations):
                state, _ = tr.iterate(state, tr.phase(i))
            prot = jax.device_get(jax.tree_util.tree_map(lambda x: x[0], state.protagonist))
            keys = trainer.seed_keys([learning_check.EVAL_SEED])
            clean = float(jax.device_get(tr.evaluate(state, keys)).mean())
            tmp = path.with_suffix(".tmp")
            with open(tmp, "wb") as f:
                pickle.dump((prot, clean), f)
            os.replace(tmp, path)
    return cfg, tr, prot, clean

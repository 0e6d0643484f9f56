"""Engine tests on a tiny Pendulum configuration: determinism, vmapped seeds, resume, checkpoints."""

import json
import os
import re
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asabench import checkpoint, runner, trainer
from conftest import params_differ, tiny_config


def _params(state):
    return jax.tree_util.tree_leaves(jax.device_get((state.protagonist.params, state.adversary.params)))


def _run(cfg, seeds, n):
    tr = trainer.make_train(cfg)
    state = tr.init_seeds(trainer.seed_keys(seeds))
    out = []
    for i in range(n):
        state, m = tr.iterate(state, tr.phase(i))
        out.append(jax.device_get(m))
    return tr, state, out


def test_same_seed_same_result_and_seeds_differ():
    cfg = tiny_config(method="asa", eta=0.05, kappa=0.05)
    _, s1, _ = _run(cfg, [0, 1], 2)
    _, s2, _ = _run(cfg, [0, 1], 2)
    for a, b in zip(_params(s1), _params(s2)):
        np.testing.assert_array_equal(a, b)
    params = (s1.protagonist.params, s1.adversary.params)
    assert params_differ(*(jax.tree_util.tree_map(lambda x, i=i: x[i], params) for i in (0, 1))), \
        "two seeds produced identical parameters"


def test_vmapped_seed_equals_seed_alone():
    cfg = tiny_config(method="asa", eta=0.05, kappa=0.05)
    _, both, _ = _run(cfg, [0, 1], 2)
    _, alone, _ = _run(cfg, [1], 2)
    for a, b in zip(_params(both), _params(alone)):
        np.testing.assert_allclose(a[1], b[0], rtol=2e-5, atol=2e-6)


def test_init_players_are_the_players_init_starts_from():
    # The bench's eval row builds its players with init_players to skip the reset; they must be
    # the ones a training run of the same seeds starts from, optimiser state and statistics too.
    cfg = tiny_config(method="asa", eta=0.05, kappa=0.05)
    tr = trainer.make_train(cfg)
    keys = trainer.seed_keys([0, 3])
    state = tr.init_seeds(keys)
    protagonist, adversary = tr.init_players_seeds(keys)
    for got, want in ((protagonist, state.protagonist), (adversary, state.adversary)):
        g, w = jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)
        assert len(g) == len(w) > 0
        for a, b in zip(g, w):
            np.testing.assert_array_equal(a, b)
    assert params_differ(*(jax.tree_util.tree_map(lambda x, i=i: x[i], protagonist.params) for i in (0, 1)))


def test_no_recompilation_across_iterations_and_budgets():
    cfg = tiny_config(method="asa", eta=0.05, kappa=0.05)
    tr, state, _ = _run(cfg, [0, 1], 1)
    compiled = tr.compiled_programs()
    for i in range(1, 4):  # both phases of the alternating schedule
        state, _ = tr.iterate(state, tr.phase(i))
    other = trainer.make_train(tiny_config(method="asa", eta=0.2, kappa=0.1, num_timesteps=10_000))
    state, _ = other.iterate(state, 0)
    jax.block_until_ready(state)
    assert tr.compiled_programs() == compiled
    assert other.compiled_programs() == compiled


def test_alternating_schedule_freezes_the_other_player():
    cfg = tiny_config(method="asa", eta=0.05, kappa=0.05)
    tr = trainer.make_train(cfg)
    state = tr.init_seeds(trainer.seed_keys([0]))
    before = jax.device_get(state)
    assert tr.phase(0) == trainer.PROTAGONIST and tr.phase(1) == trainer.ADVERSARY
    state, _ = tr.iterate(state, trainer.PROTAGONIST)
    after = jax.device_get(state)
    same = lambda a, b: all(np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))  # noqa: E731
    assert same(before.adversary.params, after.adversary.params)
    assert not same(before.protagonist.params, after.protagonist.params)
    # the frozen player's observation statistics stay too; the learner's count every step it saw
    seen = cfg.unroll_length * cfg.num_unrolls * cfg.num_envs
    assert same(before.adversary.stats, after.adversary.stats)
    np.testing.assert_array_equal(after.protagonist.stats.count - before.protagonist.stats.count, [seen])
    state, _ = tr.iterate(state, trainer.ADVERSARY)
    again = jax.device_get(state)
    assert same(after.protagonist.params, again.protagonist.params)
    assert not same(after.adversary.params, again.adversary.params)
    assert same(after.protagonist.stats, again.protagonist.stats)
    np.testing.assert_array_equal(again.adversary.stats.count - after.adversary.stats.count, [seen])


def test_resume_equals_unbroken_run(tmp_path):
    from asabench.registry import Registry

    cfg = tiny_config(method="asa", eta=0.05, kappa=0.05)
    whole = Registry(tmp_path / "a")
    ids = runner.train(cfg, [0], whole, progress=False, log=lambda *_: None)
    split = Registry(tmp_path / "b")
    runner.train(cfg, [0], split, progress=False, max_iterations=2, log=lambda *_: None)
    assert split.get_run(ids[0])["status"] == "failed"  # paused, resumable
    paused = split.get_run(ids[0])
    with pytest.raises(runner.RunStoppedError, match="stopped part-way .paused.; pass --resume"):
        runner.train(cfg, [0], split, progress=False, log=lambda *_: None)
    # the refusal leaves the row and who-trained-what as they were
    assert split.get_run(ids[0]) == paused and len(split.segments(ids[0])) == 1
    runner.train(cfg, [0], split, progress=False, resume=True, log=lambda *_: None)
    assert split.get_run(ids[0])["status"] == "completed"
    tmpl = jax.eval_shape(trainer.make_train(cfg).init, jax.random.PRNGKey(0))
    a = checkpoint.restore_state(checkpoint.latest(whole.run_dir(ids[0])), tmpl)
    b = checkpoint.restore_state(checkpoint.latest(split.run_dir(ids[0])), tmpl)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(x, y)
    assert whole.get_curve(ids[0], "eval") == split.get_curve(ids[0], "eval")
    assert whole.get_curve(ids[0], "train") == split.get_curve(ids[0], "train")
    # Each player's PPO diagnostics are stored at exactly the iterations where it learned.
    tr = trainer.make_train(cfg)
    per_iter = cfg.env_steps_per_iteration
    for player, phase in (("protagonist", trainer.PROTAGONIST), ("adversary", trainer.ADVERSARY)):
        want = [(it + 1) * per_iter for it in range(cfg.num_iterations) if tr.phase(it) == phase]
        for metric in ("entropy", "approx_kl", "grad_norm"):
            pts = whole.get_curve(ids[0], f"{player}/{metric}")
            assert [s for s, _ in pts] == want and pts == split.get_curve(ids[0], f"{player}/{metric}")
            assert all(np.isfinite(v) for _, v in pts)
        assert all(v > 0 for _, v in whole.get_curve(ids[0], f"{player}/grad_norm"))
    # Both budgets are above 0, so the share of each the adversary used is stored every iteration.
    for kind in ("attack/obs_budget_used", "attack/action_budget_used"):
        pts = whole.get_curve(ids[0], kind)
        assert [s for s, _ in pts] == [(it + 1) * per_iter for it in range(cfg.num_iterations)]
        assert all(0.0 < v <= 1.0 for _, v in pts) and pts == split.get_curve(ids[0], kind)
    # The resumed run says where it was resumed; the unbroken one has one stretch.
    assert [s["from_step"] for s in split.segments(ids[0])] == [0, 2 * per_iter]
    assert [s["from_step"] for s in whole.segments(ids[0])] == [0]
    assert [s["seeds"] for s in split.segments(ids[0])] == ["0", "0"]
    # Asking again reuses the completed run.
    assert runner.train(cfg, [0], whole, progress=False, log=lambda *_: None) == ids


def test_checkpoint_round_trip_gives_identical_actions(tmp_path):
    from asabench.registry import Registry

    cfg = tiny_config(method="nhybrid", eta=0.05, kappa=0.05)
    reg = Registry(tmp_path)
    tr = trainer.make_train(cfg)
    (run_id,) = runner.train(cfg, [3], reg, progress=False, log=lambda *_: None)
    loaded_cfg, policy, desc = runner.load_policy(reg, run_id)
    assert loaded_cfg == cfg and desc["seed"] == 3 and desc["method"] == "nhybrid"
    tmpl = jax.eval_shape(tr.init, jax.random.PRNGKey(0))
    state = checkpoint.restore_state(checkpoint.latest(reg.run_dir(run_id)), tmpl)
    obs = jax.random.normal(jax.random.PRNGKey(1), (16, tr.env.obs_size))
    from asabench.normalizer import normalize
    a1 = tr.protagonist.mode(policy["protagonist"]["params"], normalize(policy["protagonist"]["stats"], obs))
    a2 = tr.protagonist.mode(state.protagonist.params, normalize(state.protagonist.stats, obs))
    np.testing.assert_array_equal(np.asarray(a1), np.asarray(a2))
    p1 = tr.adversary.mode(policy["adversary"]["params"], normalize(policy["adversary"]["stats"], obs))
    p2 = tr.adversary.mode(state.adversary.params, normalize(state.adversary.stats, obs))
    for x, y in zip(p1, p2):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert np.abs(np.asarray(p1[0])).max() > 0  # a real (non-zero) perturbation was restored


def test_corrupt_checkpoint_is_a_clear_error(tmp_path):
    import subprocess
    import sys

    from asabench.registry import Registry

    cfg = tiny_config(method="ppo")
    reg = Registry(tmp_path)
    (run_id,) = runner.train(cfg, [0], reg, progress=False, log=lambda *_: None)
    path = checkpoint.latest(reg.run_dir(run_id))
    # Truncated array data, read from the command line: one line and nothing else, though orbax's
    # other reads are still in flight when the restore fails (they used to print a screen of
    # "Event loop is closed" tracebacks after the error, and once in CI an unretrieved failed read).
    for f in (path / "policy").rglob("d/*"):
        with open(f, "r+b") as fh:
            fh.truncate(100)
    out = subprocess.run([sys.executable, "-m", "asabench.cli", "eval", "--results", str(tmp_path), "--run", run_id,
                          "--episodes", "2"], capture_output=True, text=True, env={**os.environ, "COLUMNS": "400"})
    lines = (out.stdout + out.stderr).strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: checkpoint"), lines
    # Every file garbled, metadata included.
    for f in (path / "policy").rglob("*"):
        if f.is_file() and f.stat().st_size > 0 and "manifest" not in f.name:
            f.write_bytes(b"garbage" * 10)
    with pytest.raises(checkpoint.CheckpointError) as e:
        runner.load_policy(reg, run_id)
    assert run_id in str(e.value) and "\n" not in str(e.value)
    # The run is completed: this is its final policy, and removing it (the advice while a run is
    # still training) would only lead to a second error, so the advice is to retrain.
    assert str(e.value).endswith(f"it holds completed run {run_id}'s final policy, so retrain the run "
                                 "(train --force)"), str(e.value)
    # Removed all the same, a rerun reuses the completed run but says it cannot be used.
    assert len(checkpoint.complete_checkpoints(reg.run_dir(run_id))) >= 2
    shutil.rmtree(path)
    lines = []
    runner.train(cfg, [0], reg, progress=False, log=lines.append)
    assert lines == [f"{run_id}: already completed, reusing (pass --force to retrain); its final checkpoint "
                     f"(iteration {cfg.num_iterations}) is not here, so it cannot be evaluated or attacked until "
                     "it is retrained (--force)"]
    # The registry views say so too, rather than a plain 'completed' that eval would then refuse.
    from typer.testing import CliRunner

    from asabench.cli import app

    for args in (["ls"], ["show", run_id], ["show", run_id.rsplit("-", 1)[0]]):
        shown = CliRunner().invoke(app, [*args, "--results", str(tmp_path)], env={"COLUMNS": "250"})
        assert shown.exit_code == 0 and "completed*" in shown.stdout, shown.stdout
        assert "its final checkpoint is gone" in " ".join(shown.stdout.split()), shown.stdout


def test_resume_refuses_a_group_whose_seeds_share_no_checkpoint(tmp_path):
    """Seed 0 paused at a checkpoint, seed 1 never trained: one program for both would start both
    at iteration 0 and overwrite seed 0's progress, so --resume refuses and keeps it."""
    from asabench.registry import Registry

    cfg = tiny_config(method="ppo")
    reg = Registry(tmp_path)
    (rid0,) = runner.train(cfg, [0], reg, progress=False, max_iterations=2, log=lambda *_: None)
    kept = [p.name for p in checkpoint.complete_checkpoints(reg.run_dir(rid0))]
    steps = reg.get_run(rid0)["steps_done"]
    assert kept and steps > 0
    with pytest.raises(runner.RunStoppedError, match="share no checkpoint") as e:
        runner.train(cfg, [0, 1], reg, progress=False, resume=True, log=lambda *_: None)
    assert "seed 1: none" in str(e.value) and "\n" not in str(e.value)
    assert [p.name for p in checkpoint.complete_checkpoints(reg.run_dir(rid0))] == kept
    assert reg.get_run(rid0)["steps_done"] == steps
    runner.train(cfg, [0], reg, progress=False, resume=True, log=lambda *_: None)  # alone it resumes
    assert reg.get_run(rid0)["status"] == "completed"


def test_a_completed_run_whose_final_checkpoint_is_gone_is_not_loaded(tmp_path):
    """With the final checkpoint removed, the latest left is an earlier policy: evaluating or
    attacking it under the completed run's name would store another policy's numbers."""
    import shutil

    from asabench.registry import Registry

    cfg = tiny_config(method="ppo")
    reg = Registry(tmp_path)
    (run_id,) = runner.train(cfg, [2], reg, progress=False, log=lambda *_: None)
    found = checkpoint.complete_checkpoints(reg.run_dir(run_id))
    assert len(found) == 2 and int(found[-1].name) == cfg.num_iterations
    runner.load_policy(reg, run_id)
    shutil.rmtree(found[-1])
    with pytest.raises(checkpoint.CheckpointError, match=f"latest checkpoint is iteration {int(found[0].name)}"):
        runner.load_policy(reg, run_id)


def test_a_flipped_byte_in_a_checkpoint_is_caught_by_its_checksum(tmp_path):
    """orbax restores a same-size garbled file without complaint (a wrong policy, then a wrong
    stored evaluation); the checksums written with the checkpoint catch it."""
    from asabench.registry import Registry

    cfg = tiny_config(method="ppo")
    reg = Registry(tmp_path)
    (run_id,) = runner.train(cfg, [1], reg, progress=False, log=lambda *_: None)
    path = checkpoint.latest(reg.run_dir(run_id))
    listed = json.loads((path / checkpoint.CHECKSUMS).read_text())
    assert any(k.startswith("state/") for k in listed) and any(k.startswith("policy/") for k in listed)
    _, clean, _ = runner.load_policy(reg, run_id)
    data = max((f for f in (path / "policy").rglob("*") if f.is_file()), key=lambda f: f.stat().st_size)
    original = data.read_bytes()
    flipped = bytearray(original)
    for i in range(len(flipped) // 2, len(flipped) // 2 + 64):
        flipped[i] ^= 0xFF
    data.write_bytes(bytes(flipped))
    with pytest.raises(checkpoint.CheckpointError, match="does not match its checksum") as e:
        runner.load_policy(reg, run_id)
    assert "\n" not in str(e.value) and data.relative_to(path).as_posix() in str(e.value)
    # A checkpoint from before checksums existed is restored unchecked (here: the intact one).
    data.write_bytes(original)
    (path / checkpoint.CHECKSUMS).unlink()
    _, again, _ = runner.load_policy(reg, run_id)
    for x, y in zip(jax.tree_util.tree_leaves(clean), jax.tree_util.tree_leaves(again)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # A listed file that is gone is an error too.
    (path / checkpoint.CHECKSUMS).write_text(json.dumps(listed))
    next(f for f in (path / "state").rglob("*") if f.is_file() and f.name != "_CHECKPOINT_METADATA").unlink()
    tmpl = jax.eval_shape(trainer.make_train(cfg).init, jax.random.PRNGKey(0))
    with pytest.raises(checkpoint.CheckpointError, match="is missing"):
        checkpoint.restore_state(path, tmpl)


def test_stray_reads_of_a_failed_restore_are_not_reported_but_others_are(tmp_path, monkeypatch):
    """The race the command-line test above can lose: after one leaf's read fails, another read
    of the same checkpoint fails too and is garbage-collected unretrieved, and asyncio logs it
    with a traceback. Made deterministic here with a real event loop and real garbage collection."""
    import asyncio
    import gc
    import logging

    path = tmp_path / "ckpt"
    checkpoint._save_tree(path, {"w": np.ones((64, 64), np.float32), "b": np.ones(64, np.float32)})
    for f in path.rglob("d/*"):
        with open(f, "r+b") as fh:
            fh.truncate(100)
    template = {"w": np.zeros((64, 64), np.float32), "b": np.zeros(64, np.float32)}
    with pytest.raises(checkpoint.CheckpointError):
        checkpoint._restore_tree(path, template)

    def unretrieved_failure(text):
        async def read():
            raise ValueError(text)

        async def main():
            asyncio.ensure_future(read())  # nobody awaits it, as orbax's abandoned reads
            await asyncio.sleep(0.01)

        asyncio.run(main())
        gc.collect()

    records = []
    handler = logging.Handler()
    handler.emit = records.append
    logging.getLogger("asyncio").addHandler(handler)
    try:
        unretrieved_failure(f'FAILED_PRECONDITION: Error reading local file "{path.absolute()}/d/0": Invalid data')
        assert records == []
        unretrieved_failure(f'FAILED_PRECONDITION: Error reading local file "{tmp_path / "other"}/d/0"')
        assert len(records) == 1 and records[0].getMessage().startswith("Task exception was never retrieved")
        unretrieved_failure(f'FAILED_PRECONDITION: Error reading local file "{path.absolute()}2/d/0"')  # a sibling
        assert len(records) == 2
    finally:
        logging.getLogger("asyncio").removeHandler(handler)

    # The other route: a read that finishes after the loop closed reports through sys.unraisablehook.
    import sys
    from types import SimpleNamespace

    reported = []
    monkeypatch.setattr(sys, "unraisablehook", reported.append)
    checkpoint._quiet_stray_reads()
    for exc in (RuntimeError("Event loop is closed"), ValueError(f'Error reading "{path.absolute()}/d/0"'),
                ValueError(f'Error reading "{tmp_path / "other"}/d/0"')):
        sys.unraisablehook(SimpleNamespace(exc_value=exc))
    assert [str(u.exc_value) for u in reported] == [f'Error reading "{tmp_path / "other"}/d/0"']


def test_divergence_stops_with_iteration_named(tmp_path, monkeypatch):
    from asabench.registry import Registry

    cfg = tiny_config(method="ppo", learning_rate=1e30)
    reg = Registry(tmp_path)
    with pytest.raises(runner.TrainingDiverged, match="iteration"):
        runner.train(cfg, [0], reg, progress=False, log=lambda *_: None)
    (run,) = reg.find_runs()
    assert run["status"] == "failed"


def test_the_tanh_entropy_estimator_trains_both_players():
    """entropy_estimator='tanh' (brax's squashed-policy entropy) runs the same program shape with a
    sampled entropy: finite, and below the Gaussian's, which it corrects by log(1 - tanh^2) <= 0."""
    def entropies(estimator):
        tr = trainer.make_train(tiny_config(method="asa", eta=0.1, kappa=0.1, entropy_estimator=estimator))
        state = tr.init_seeds(trainer.seed_keys([0]))
        out = {}
        for i, player in enumerate(("protagonist", "adversary")):  # the alternating schedule's first two
            before = jax.device_get(getattr(state, player).params)
            state, m = tr.iterate(state, tr.phase(i))
            out[f"{player}/entropy"] = float(np.asarray(m[f"{player}/entropy"]).ravel()[0])
            assert params_differ(before, getattr(state, player).params), (estimator, player)
        return out

    gauss, tanh = entropies("gaussian"), entropies("tanh")
    assert set(gauss) == set(tanh) == {"protagonist/entropy", "adversary/entropy"}
    for k in gauss:
        assert np.isfinite(tanh[k]) and tanh[k] < gauss[k], (k, gauss, tanh)


def test_a_run_touches_its_heartbeat_between_checkpoints(tmp_path, monkeypatch):
    from asabench.registry import Registry

    touched = []
    monkeypatch.setattr(runner, "HEARTBEAT_EVERY_S", -1.0)  # every iteration, as if each took minutes
    monkeypatch.setattr(Registry, "touch", lambda self, run_id: touched.append(run_id))
    reg = Registry(tmp_path)
    (rid,) = runner.train(tiny_config(method="ppo", checkpoint_every=100), [0], reg, progress=False,
                          log=lambda *_: None)
    assert touched == [rid] * 4  # 4 iterations and one checkpoint, at the end
    assert reg.get_run(rid)["status"] == "completed"


def test_ctrl_c_leaves_a_paused_run_not_a_failed_one(tmp_path, monkeypatch):
    from asabench.registry import Registry

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(runner, "_train_group", interrupted)
    reg = Registry(tmp_path)
    with pytest.raises(KeyboardInterrupt):
        runner.train(tiny_config(method="ppo"), [0], reg, progress=False, log=lambda *_: None)
    (run,) = reg.find_runs()
    assert run["status"] == "failed" and run["message"] == runner.INTERRUPTED
    assert reg.shown_status(run) == "paused"


@pytest.mark.parametrize("method", ["asa", "nhybrid"])
def test_behaviour_log_probs_are_what_the_loss_recomputes(method):
    """The log-probabilities stored at acting time are the ones the loss recomputes before any
    gradient step, for both players and both adversary heads: with one epoch of one minibatch
    the loss sees the unchanged parameters, so the approximate KL must be 0. Observation
    normalisation is off because its statistics are updated from the batch before the loss (as
    in brax), which moves the policy and would make the KL non-zero by design."""
    cfg = tiny_config(method=method, eta=0.1, kappa=0.1, num_minibatches=1, num_updates_per_batch=1,
                      normalize_observations=False)
    # The schedule opens with the protagonist's phase; one iteration more and both have learned.
    tr, _, metrics = _run(cfg, [0], cfg.protagonist_phase + 1)
    player = {trainer.PROTAGONIST: "protagonist", trainer.ADVERSARY: "adversary"}
    learned = {m: v for it, out in enumerate(metrics) for m, v in out.items()
               if m == f"{player[tr.phase(it)]}/approx_kl"}
    assert set(learned) == {"protagonist/approx_kl", "adversary/approx_kl"}, metrics
    for name, kl in learned.items():
        assert abs(float(np.asarray(kl).mean())) < 1e-6, (name, kl)
    # With normalisation on, the statistics' first update shifts the protagonist's policy.
    cfg = tiny_config(method=method, eta=0.1, kappa=0.1, num_minibatches=1, num_updates_per_batch=1)
    _, _, metrics = _run(cfg, [0], 1)
    assert abs(float(np.asarray(metrics[0]["protagonist/approx_kl"]).mean())) > 1e-4


def test_retraining_a_victim_resets_its_attackers_and_their_evaluations(tmp_path):
    """An attacker's id names its victim's config, not its weights: after `train --force` it would
    otherwise be reused against a policy it never saw."""
    from asabench.registry import Registry

    reg = Registry(tmp_path)
    cfg = tiny_config()
    (victim,) = [r.run_id for r in runner.claim_seeds(reg, cfg, [0], resume=False, force=False)]
    reg.complete_run(victim, 100)
    other = "other-victim-s0"
    for rid, kind, parent in ((f"{victim}-atk", "attack", victim), (other, "train", None)):
        reg.claim_run(rid, kind=kind, task=cfg.env, method="asa", eta=0.1, kappa=0.1, seed=0, config={},
                      code_version=None, packages=None, device=None, num_timesteps=100, parent=parent)
        reg.complete_run(rid, 100)
    attacker = f"{victim}-atk"
    (reg.run_dir(attacker) / "checkpoints" / "00000001").mkdir(parents=True)
    spec = dict(attack="hybrid", eta=0.1, kappa=0.1, mass_scale=1.0, damping_scale=1.0, episodes=2,
                deterministic=True, backend="mjx")
    reg.put_evaluation({**spec, "run_id": victim, "attacker": attacker, "returns": [1.0, 2.0]})
    reg.put_evaluation({**spec, "run_id": other, "attacker": attacker, "returns": [3.0, 4.0]})  # a transfer attack
    reg.put_evaluation({**spec, "run_id": other, "attacker": None, "attack": "random-hybrid", "returns": [5.0, 6.0]})

    runner.claim_seeds(reg, cfg, [0], resume=False, force=False)  # a plain re-claim of a completed run
    assert reg.get_run(attacker)["status"] == "completed" and len(reg.find_evaluations()) == 3

    runner.claim_seeds(reg, cfg, [0], resume=False, force=True)
    run = reg.get_run(attacker)
    assert run["status"] == "failed" and run["steps_done"] == 0 and "was retrained" in run["message"]
    assert not (reg.run_dir(attacker) / "checkpoints").exists()
    assert [e["attack"] for e in reg.find_evaluations()] == ["random-hybrid"]
    assert reg.get_run(other)["status"] == "completed"


def test_a_description_without_what_loading_needs_is_a_checkpoint_error(tmp_path):
    (tmp_path / checkpoint.DESCRIPTION).write_text('{"obs_size": 3}')
    with pytest.raises(checkpoint.CheckpointError, match="lacks config, action_size"):
        checkpoint.read_description(tmp_path)
    (tmp_path / checkpoint.DESCRIPTION).write_text("[1, 2]")
    with pytest.raises(checkpoint.CheckpointError, match="lacks config, obs_size, action_size"):
        checkpoint.read_description(tmp_path)
    # Both say what to remove, as a corrupt checksum does: the checkpoint, not the run.
    (tmp_path / checkpoint.DESCRIPTION).write_text('{"config": {')
    with pytest.raises(checkpoint.CheckpointError, match=r"corrupt \(not JSON\); remove .* previous checkpoint"):
        checkpoint.read_description(tmp_path)
    (tmp_path / checkpoint.DESCRIPTION).write_text("{}")
    with pytest.raises(checkpoint.CheckpointError, match=f"lacks .*; remove {re.escape(str(tmp_path))} to train on"):
        checkpoint.read_description(tmp_path)


def test_attacker_trains_against_its_own_seeds_victim_and_leaves_it_frozen(tmp_path):
    # Attacker seed s must attack victim seed s: its protagonist is that victim's final weights and
    # normaliser, bit for bit, in its final checkpoint, while its adversary learns.
    from asabench.attacks.learned import attacker_config, train_attackers
    from asabench.registry import Registry

    reg = Registry(tmp_path / "r")
    cfg = tiny_config(method="ppo")
    victims = runner.train(cfg, [0, 1], reg, progress=False, log=lambda *_: None)
    attackers = train_attackers(reg, victims, "hybrid", 0.1, 0.1, cfg.env_steps_per_iteration * 2,
                                progress=False, log=lambda *_: None)
    assert [reg.get_run(a)["parent"] for a in attackers] == victims
    # the victims' clean returns are theirs: an attacker evaluates nothing while it trains
    assert all(reg.get_curve(v, "eval") for v in victims)
    assert not any(reg.get_curve(a, "eval") for a in attackers)

    def final(run_id, run_cfg):
        tmpl = jax.eval_shape(trainer.make_train(run_cfg).init, jax.random.PRNGKey(0))
        return checkpoint.restore_state(checkpoint.latest(reg.run_dir(run_id)), tmpl)

    leaves = lambda t: jax.tree_util.tree_leaves(jax.device_get(t))  # noqa: E731
    att_cfg = attacker_config(cfg, "hybrid", 0.1, 0.1, cfg.env_steps_per_iteration * 2)
    victim_states = [final(v, cfg) for v in victims]
    assert params_differ(victim_states[0].protagonist.params, victim_states[1].protagonist.params)
    att_trainer = trainer.make_train(att_cfg)
    for seed, (attacker, victim) in enumerate(zip(attackers, victim_states)):
        fresh = att_trainer.init(jax.random.PRNGKey(seed))  # where this seed's adversary started
        got = final(attacker, att_cfg)
        for x, y in zip(leaves((got.protagonist.params, got.protagonist.stats)),
                        leaves((victim.protagonist.params, victim.protagonist.stats))):
            np.testing.assert_array_equal(x, y)
        assert int(got.iteration) == 2
        assert params_differ(got.adversary.params, fresh.adversary.params)


def test_a_seed_that_diverges_fails_alone_and_resumes_from_its_last_good_checkpoint(tmp_path, monkeypatch):
    """Seeds are independent inside one vmapped program: when seed 1's parameters turn NaN at
    iteration 3, seed 0 trains on and completes; seed 1 fails, keeps its iteration-2 checkpoint
    and no curve point after it, and the command ends non-zero naming it. `--resume` then
    finishes seed 1 from that checkpoint."""
    from asabench.registry import Registry

    reg = Registry(tmp_path / "r")
    cfg = tiny_config(method="ppo")
    real = trainer.Trainer.iterate

    def poisoned(self, state, phase):
        state, metrics = real(self, state, phase)
        if int(state.iteration[1]) == 3:  # the iteration just run was the third
            nan = lambda x: x.at[1].set(jnp.nan) if jnp.issubdtype(x.dtype, jnp.floating) else x  # noqa: E731
            state = state.replace(protagonist=state.protagonist.replace(
                params=jax.tree.map(nan, state.protagonist.params)))
            metrics = {**metrics, "finite": metrics["finite"].at[1].set(False)}
        return state, metrics

    monkeypatch.setattr(trainer.Trainer, "iterate", poisoned)
    ids = runner.run_ids(cfg, [0, 1])
    with pytest.raises(runner.TrainingDiverged, match=rf"1 seed\(s\) diverged, the others are stored: {ids[1]} "
                                                     r"diverged: non-finite loss or parameter at iteration 3"):
        runner.train(cfg, [0, 1], reg, progress=False, log=lambda *_: None)
    assert reg.get_run(ids[0])["status"] == "completed"
    lost = reg.get_run(ids[1])
    assert lost["status"] == "failed" and lost["message"].startswith("diverged")
    assert int(checkpoint.latest(reg.run_dir(ids[1])).name) == 2
    per_iter = cfg.env_steps_per_iteration
    assert max(s for s, _ in reg.get_curve(ids[0], "protagonist/policy_loss")) == 4 * per_iter
    assert max(s for s, _ in reg.get_curve(ids[1], "protagonist/policy_loss")) == 2 * per_iter

    monkeypatch.setattr(trainer.Trainer, "iterate", real)
    assert runner.train(cfg, [0, 1], reg, resume=True, progress=False, log=lambda *_: None) == ids
    assert reg.get_run(ids[1])["status"] == "completed"
    # seed 0, completed, is reused; seed 1 trains on alone, and its second stretch says so
    assert [s["seeds"] for s in reg.segments(ids[0])] == ["0,1"]
    assert [s["seeds"] for s in reg.segments(ids[1])] == ["0,1", "1"]
    assert int(checkpoint.latest(reg.run_dir(ids[1])).name) == 4

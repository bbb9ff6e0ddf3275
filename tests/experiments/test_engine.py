import numpy as np
import pytest

from eventsae.experiments.engine.db import TrialDB, db_path
from eventsae.experiments.engine.runner import run_trials
from eventsae.experiments.engine.trials import BASELINE, Condition, plan_batches
from eventsae.experiments.toy import FEATURE_PLUS_X, toy_engine
from eventsae.experiments.toy import TOY_SITE as SITE
from eventsae.experiments.toy import toy_factories as factories
from eventsae.interventions import InterventionError
from eventsae.rundir import RunDirError


def _zero(f, tk="action"):
    return Condition(kind="latent_edit", site=SITE, features=(f,), alpha=0.0, token_kind=tk)


def test_planted_feature_is_causal_and_others_are_not(tmp_path):
    engine = toy_engine()
    conds = [_zero(FEATURE_PLUS_X), _zero(5), _zero(11), _zero(FEATURE_PLUS_X, tk="state"),
             Condition(kind="reconstruction", site=SITE)]
    s = run_trials(db_path(tmp_path), engine, conds, progress=False, **factories())
    assert s.n_run == 12 * 6 and s.n_done_before == 0
    with TrialDB.open(db_path(tmp_path)) as db:
        df = db.trials()
    sr = df.groupby("condition")["success"].mean()
    assert sr["baseline"] == 1.0
    assert sr[_zero(FEATURE_PLUS_X).id] == 0.0  # the planted direction carries all +x motion
    assert sr[_zero(5).id] == 1.0 and sr[_zero(11).id] == 1.0  # other features do not matter
    assert sr[_zero(FEATURE_PLUS_X, "state").id] == 1.0  # state tokens do not feed the action
    assert sr[Condition(kind="reconstruction", site=SITE).id] == 1.0
    zero = df[df["condition"] == _zero(FEATURE_PLUS_X).id]
    base = df[df["condition"] == "baseline"]
    assert (zero["steps"] == 30).all() and zero["steps_to_success"].isna().all()
    assert (zero["final_ee_goal_dist"].to_numpy() > base["final_ee_goal_dist"].to_numpy() + 0.2).all()
    assert base["steps_to_success"].between(3, 20).all()
    d = zero["diagnostics"].iloc[0]
    assert d["n_tokens"] == 30 and 0 < d["mean_rel_update"] < 1


def test_alpha_one_rollouts_equal_baseline(tmp_path):
    engine = toy_engine(n_seeds=6)
    ident = Condition(kind="latent_edit", site=SITE, features=(FEATURE_PLUS_X, 4), alpha=1.0)
    run_trials(db_path(tmp_path), engine, [ident], progress=False, **factories())
    with TrialDB.open(db_path(tmp_path)) as db:
        df = db.trials(with_paths=True)
    a, b = df[df["condition"] == "baseline"], df[df["condition"] == ident.id]
    for pa, pb in zip(a["ee_path"], b["ee_path"]):
        assert np.array_equal(pa, pb)


def test_two_rankings_with_the_same_feature_set_share_one_condition_and_its_trials(tmp_path):
    engine = toy_engine(n_seeds=4)
    first = Condition(kind="latent_edit", site=SITE, features=(FEATURE_PLUS_X, 4), alpha=0.0, token_kind="action")
    second = Condition(kind="latent_edit", site=SITE, features=(4, FEATURE_PLUS_X), alpha=0.0, token_kind="action")
    assert first == second and first.id == second.id
    # order still matters where it means something: a steer is of one feature, and a different set is another edit
    assert Condition(kind="latent_edit", site=SITE, features=(4, 5), alpha=0.0).id != first.id
    s = run_trials(db_path(tmp_path), engine, [first, second], progress=False, **factories())
    assert s.n_run == 2 * 4  # the baseline and one edit, not two
    with TrialDB.open(db_path(tmp_path)) as db:
        df = db.trials()
    assert set(df["condition"]) == {"baseline", first.id}
    assert df.loc[df["condition"] == second.id, "success"].mean() == 0.0


def test_resume_skips_done_batches_and_rejects_other_config(tmp_path):
    engine = toy_engine(n_seeds=8, batch_size=4)
    p = db_path(tmp_path)
    s1 = run_trials(p, engine, [_zero(3)], progress=False, **factories())
    assert (s1.n_run, s1.n_done_before) == (16, 0)
    s2 = run_trials(p, engine, [_zero(3), _zero(FEATURE_PLUS_X)], progress=False, **factories())
    assert (s2.n_done_before, s2.n_run, s2.n_batches_run) == (16, 8, 2)
    s3 = run_trials(p, engine, [_zero(3), _zero(FEATURE_PLUS_X)], progress=False, **factories())
    assert s3.n_run == 0
    with TrialDB.open(p) as db:
        assert db.count() == 24
    with pytest.raises(RunDirError, match="keys differ: seeds"):
        run_trials(p, toy_engine(n_seeds=9, batch_size=4), [_zero(3)], progress=False, **factories())
    with pytest.raises(RunDirError, match="batch_size"):
        TrialDB.open(p, toy_engine(n_seeds=8, batch_size=2))


def test_bad_input_fails_before_any_rollout(tmp_path):
    engine = toy_engine(n_seeds=4)
    p = db_path(tmp_path)
    with pytest.raises(InterventionError, match="out of range"):
        run_trials(p, engine, [_zero(999)], progress=False, **factories())
    with pytest.raises(InterventionError, match="trained at site"):
        run_trials(p, engine, [Condition(kind="reconstruction", site="backbone.blocks.1.hook_resid_post")], progress=False,
                   env_factory=factories()["env_factory"], policy_factory=factories()["policy_factory"],
                   sae_factory=lambda site: factories()["sae_factory"](SITE))
    with pytest.raises(InterventionError, match="no site"):
        run_trials(p, engine, [Condition(kind="reconstruction", site="backbone.blocks.5.hook_resid_post")], progress=False,
                   **factories())
    with pytest.raises(ValueError, match="alpha"):
        Condition(kind="latent_edit", site=SITE, features=(1,), alpha=float("nan"))
    with pytest.raises(ValueError, match="outside the engine"):
        plan_batches(engine, [(_zero(1), ["reach-up"])])
    with TrialDB.open(p) as db:
        assert db.count() == 0  # nothing ran


def test_redirect_condition_ids_are_stable_and_distinct_by_seed_and_alpha():
    from eventsae.experiments.engine.worker import condition_hook
    from eventsae.experiments.toy import make_toy_policy, toy_sae
    from eventsae.interventions import RedirectedEdit

    c = Condition(kind="redirect", site=SITE, features=(0, 2), alpha=0.0, token_kind="action", seed=3)
    assert c.id == f"redirect|{SITE}|f=0,2|a=0|s=3|tk=action"
    assert Condition(kind="redirect", site=SITE, features=(0, 2), alpha=0.0, token_kind="action", seed=3).id == c.id
    others = [c.model_copy(update={"seed": 4}), c.model_copy(update={"alpha": 0.5}),
              Condition(kind="latent_edit", site=SITE, features=(0, 2), alpha=0.0, token_kind="action")]
    assert len({c.id, *(o.id for o in others)}) == 4
    with pytest.raises(ValueError, match="needs features"):
        Condition(kind="redirect", site=SITE, alpha=0.0)
    iv = condition_hook(c, toy_sae(SITE), make_toy_policy())
    assert isinstance(iv, RedirectedEdit) and iv.features == [0, 2] and iv.alpha == 0.0 and iv.seed == 3
    assert iv.token_kind == "action"


def test_paired_batches_share_seeds():
    engine = toy_engine(n_seeds=10, tasks=("reach-right", "reach-up"), batch_size=4)
    batches = plan_batches(engine, [(_zero(1), ["reach-up"])])
    by = {}
    for b in batches:
        by.setdefault((b.condition.id, b.task), []).extend(b.seeds)
    assert by[("baseline", "reach-up")] == by[(_zero(1).id, "reach-up")] == list(range(100, 110))
    assert ("baseline", "reach-right") not in by  # baseline runs where conditions run
    assert BASELINE.id == "baseline"


@pytest.mark.parametrize("pipeline", [False, True])
def test_grouped_sweep_matches_one_batch_at_a_time(tmp_path, pipeline):
    """Batches of several conditions stepped together give each trial the outcome it has alone
    (in one env batch, or pipelined in two halves)."""
    from eventsae.experiments.engine.executors import LocalExecutor
    from eventsae.experiments.engine.trials import plan_groups

    conds = [_zero(FEATURE_PLUS_X), _zero(5), Condition(kind="reconstruction", site=SITE),
             Condition(kind="steer", site=SITE, features=(FEATURE_PLUS_X,), alpha=-3.0, token_kind="action")]
    alone, grouped = toy_engine(n_seeds=8, batch_size=4), toy_engine(n_seeds=8, batch_size=4, group_rows=16)
    groups = plan_groups(grouped, plan_batches(grouped, conds))
    assert [sum(len(b.seeds) for b in g) for g in groups] == [16, 16, 8]  # 10 batches of 4 rows
    assert len(plan_groups(alone, plan_batches(alone, conds))) == 10
    sizes = []
    f = factories()
    make_policy = f["policy_factory"]

    def counting_policy():
        pol = make_policy()
        act = pol.act

        def counted(obs, slots=None):
            sizes.append(len(obs.instruction))
            return act(obs, slots=slots)

        pol.act = counted
        return pol

    s = run_trials(db_path(tmp_path / "g"), grouped, conds, progress=False, executor=LocalExecutor(pipeline=pipeline),
                   **{**f, "policy_factory": counting_policy})
    assert (s.n_run, s.n_batches_run) == (40, 10)
    assert max(sizes) == (8 if pipeline else 16) and min(sizes) < (4 if pipeline else 8)  # decided rows leave the batch
    run_trials(db_path(tmp_path / "a"), alone, conds, progress=False, executor=LocalExecutor(pipeline=False), **factories())
    with TrialDB.open(db_path(tmp_path / "g")) as db:
        g = db.trials(with_paths=True)
    with TrialDB.open(db_path(tmp_path / "a")) as db:
        a = db.trials(with_paths=True)
    assert list(g["condition"]) == list(a["condition"]) and list(g["seed"]) == list(a["seed"])
    assert list(g["success"]) == list(a["success"]) and list(g["steps"]) == list(a["steps"])
    for pg, pa in zip(g["ee_path"], a["ee_path"]):
        np.testing.assert_allclose(pg, pa, atol=1e-5)
    for dg, da in zip(g["diagnostics"], a["diagnostics"]):  # per-trial diagnostics, not mixed across conditions
        assert dg.keys() == da.keys()
        for k in dg:
            assert dg[k] == pytest.approx(da[k], rel=1e-4, abs=1e-6)
    sr = g.groupby("condition")["success"].mean()
    assert sr[_zero(FEATURE_PLUS_X).id] == 0.0 and sr["baseline"] == 1.0 and sr[_zero(5).id] == 1.0
    with pytest.raises(ValueError, match="group_rows = 2 is smaller"):
        toy_engine(batch_size=4, group_rows=2)


def test_slot_router_edits_only_its_rows():
    import torch

    from eventsae.interventions import SlotRouter
    from eventsae.sites import ForwardInfo

    def add(c):
        def fn(h, info):
            fn.seen = list(info.batch_slots)
            return h + c
        return fn

    first, second, ident = add(1.0), add(10.0), (lambda h, info: h)
    router = SlotRouter([(0, 2, first), (4, 2, second), (2, 2, ident)])
    h = torch.zeros(6, 3, 2)
    info = ForwardInfo("backbone", 0, 0, np.array(["text"] * 3), np.full(3, -1), np.array([5, 0, 1, 2, 3, 4]))
    out = router(h, info)
    assert out[:, 0, 0].tolist() == [10.0, 1.0, 1.0, 0.0, 0.0, 10.0]
    assert first.seen == [0, 1] and second.seen == [1, 0]  # slots renumbered per route
    assert h.abs().sum() == 0  # the input is not modified in place
    assert router(h, ForwardInfo("backbone", 0, 0, np.array(["text"] * 3), np.full(3, -1), np.array([2, 3, 2, 3, 2, 3]))) is h


def test_reach_and_action_change_are_recorded_and_zero_for_a_feature_that_never_fires(tmp_path):
    from eventsae.experiments.tables import finer_columns

    engine = toy_engine(n_seeds=4)
    fires, dead = _zero(FEATURE_PLUS_X), _zero(20, tk=None)  # feature 20 (+e_10) never fires at block 0's output
    run_trials(db_path(tmp_path), engine, [fires, dead], progress=False, **factories())
    with TrialDB.open(db_path(tmp_path)) as db:
        df = db.trials(with_paths=True)
    f, d = finer_columns(df, fires.id), finer_columns(df, dead.id)
    assert f["forward_reach"] > 0.9 and f["row_reach"] > 0 and f["rel_update"] > 0 and f["action_change"] > 0
    assert d["forward_reach"] == 0 and d["action_change"] == 0
    acts = df[df["condition"] == "baseline"]["actions"].iloc[0]
    assert acts.ndim == 2 and len(acts) == df[df["condition"] == "baseline"]["steps"].iloc[0]


def test_local_executor_keeps_its_worker_across_sweeps(tmp_path):
    from eventsae.experiments.engine.executors import LocalExecutor

    engine = toy_engine(n_seeds=4)
    fac = factories()
    built = []
    env_factory = fac["env_factory"]

    def counting_env_factory(task, n):
        built.append((task, n))
        return env_factory(task, n)

    fac["env_factory"] = counting_env_factory
    ex = LocalExecutor()
    run_trials(db_path(tmp_path), engine, [_zero(3)], progress=False, executor=ex, **fac)
    n_first = len(built)
    run_trials(db_path(tmp_path), engine, [_zero(5)], progress=False, executor=ex, **fac)
    assert n_first > 0 and len(built) == n_first  # the second sweep reuses the envs
    ex.close()
    run_trials(db_path(tmp_path), engine, [_zero(7)], progress=False, executor=ex, **fac)
    assert len(built) == 2 * n_first


def test_pipelined_group_steps_one_half_while_the_policy_acts_on_the_other(tmp_path):
    """Every env call runs on the worker's one env thread; a pipelined group overlaps the two halves
    (an env step of one half and a forward of the other at the same time), is faster when both cost
    per row, and gives the trials of the unpipelined run."""
    import threading
    import time

    from eventsae.experiments.engine.executors import LocalExecutor
    from eventsae.experiments.toy import make_toy_env, make_toy_policy, toy_sae

    env_threads: set[int] = set()
    in_step = threading.Event()
    overlapped = []
    built = []

    class ObservedEnv:
        def __init__(self, task, n):
            env_threads.add(threading.get_ident())
            built.append((task, n))
            self._env = make_toy_env(task, n)
            self.n, self.max_steps = self._env.n, self._env.max_steps

        def reset(self, variations, seeds):
            env_threads.add(threading.get_ident())
            return self._env.reset(variations, seeds)

        def step(self, actions, active=None):
            env_threads.add(threading.get_ident())
            in_step.set()
            try:
                time.sleep(0.002 * int(np.sum(active)) if active is not None else 0.002 * self.n)  # cost per row
                return self._env.step(actions, active=active)
            finally:
                in_step.clear()

        def close(self):
            env_threads.add(threading.get_ident())

    def slow_policy():
        pol = make_toy_policy()
        act = pol.act

        def timed(obs, slots=None):
            time.sleep(0.002 * len(obs.instruction))
            overlapped.append(in_step.is_set())
            return act(obs, slots=slots)

        pol.act = timed
        return pol

    conds = [_zero(FEATURE_PLUS_X), _zero(5), Condition(kind="reconstruction", site=SITE)]
    engine = toy_engine(n_seeds=8, batch_size=4, group_rows=16)
    walls, tables = {}, {}
    for pipeline in (False, True):
        env_threads.clear()
        overlapped.clear()
        built.clear()
        ex = LocalExecutor(pipeline=pipeline)
        t0 = time.perf_counter()
        run_trials(db_path(tmp_path / str(pipeline)), engine, conds, progress=False, executor=ex,
                   env_factory=ObservedEnv, policy_factory=slow_policy, sae_factory=toy_sae)
        walls[pipeline] = time.perf_counter() - t0
        ex.close()
        assert len(env_threads) == 1 and threading.get_ident() not in env_threads  # one env thread, not this one
        assert any(overlapped) == pipeline
        # two groups of 16 rows: one env batch of 16, or two of 8 (the pipelined halves)
        assert sorted(built) == sorted([(t, 8) for t in engine.tasks] * 2 if pipeline else [(t, 16) for t in engine.tasks])
        with TrialDB.open(db_path(tmp_path / str(pipeline))) as db:
            tables[pipeline] = db.trials(with_paths=True)
    assert walls[True] < 0.8 * walls[False], walls  # measured about 0.6 on 2 cores
    a, b = tables[False], tables[True]
    assert list(a["condition"]) == list(b["condition"]) and list(a["success"]) == list(b["success"])
    assert list(a["steps"]) == list(b["steps"])
    for pa, pb in zip(a["ee_path"], b["ee_path"]):
        np.testing.assert_allclose(pa, pb, atol=1e-6)


def test_a_database_without_group_rows_opens_under_one_batch_per_group(tmp_path):
    """An engine config stored with group_rows = None (one batch per group) is the config that names
    group_rows = batch_size, so `--group-rows <batch size>` reopens such a database; another size is refused."""
    from eventsae.experiments.engine.db import config_hash

    implicit, explicit = toy_engine(n_seeds=4, batch_size=2), toy_engine(n_seeds=4, batch_size=2, group_rows=2)
    assert implicit.group_rows == 2 and config_hash(implicit) == config_hash(explicit)
    p = db_path(tmp_path)
    run_trials(p, implicit, [_zero(3)], progress=False, **factories())
    import json
    import sqlite3

    with sqlite3.connect(p) as conn:  # as a database written before: group_rows stored as null
        stored = json.loads(conn.execute("SELECT value FROM meta WHERE key = 'engine'").fetchone()[0])
        stored["group_rows"] = None
        conn.execute("UPDATE meta SET value = ? WHERE key = 'engine'", (json.dumps(stored, sort_keys=True),))
    assert run_trials(p, explicit, [_zero(3)], progress=False, **factories()).n_run == 0
    with pytest.raises(RunDirError, match="group_rows"):
        TrialDB.open(p, toy_engine(n_seeds=4, batch_size=2, group_rows=4))


def test_pipeline_default_threads_and_envs_without_an_active_mask(tmp_path):
    """Pipelining is on by default only with two or more cores (one torch thread: off); a pipelined group
    runs the policy on one torch thread less and restores it; an env whose step takes no active mask
    gets halves of exactly its rows (no padding), with the same trials."""
    import torch

    from eventsae.experiments.engine.worker import TrialWorker, usable_cores
    from eventsae.experiments.toy import make_toy_env, make_toy_policy, toy_sae

    engine = toy_engine(n_seeds=6, batch_size=3, group_rows=9)  # 8 batches: groups of 9, 9 and 6 rows
    f = factories()
    assert TrialWorker(f["env_factory"], f["policy_factory"], f["sae_factory"], engine, torch_threads=1).pipeline is False
    assert TrialWorker(f["env_factory"], f["policy_factory"], f["sae_factory"], engine).pipeline is (usable_cores() >= 2)

    threads_seen, built = [], []

    class NoMaskEnv:
        def __init__(self, task, n):
            built.append(n)
            self._env = make_toy_env(task, n)
            self.n, self.max_steps = self._env.n, self._env.max_steps

        def reset(self, variations, seeds):
            return self._env.reset(variations, seeds)

        def step(self, actions):
            return self._env.step(actions)

    def counting_policy():
        pol = make_toy_policy()
        act = pol.act

        def timed(obs, slots=None):
            threads_seen.append(torch.get_num_threads())
            return act(obs, slots=slots)

        pol.act = timed
        return pol

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        tables = {}
        for pipeline in (False, True):
            threads_seen.clear()
            built.clear()
            w = TrialWorker(NoMaskEnv, counting_policy, toy_sae, engine, pipeline=pipeline)
            from eventsae.experiments.engine.trials import plan_batches, plan_groups

            groups = plan_groups(engine, plan_batches(engine, [_zero(FEATURE_PLUS_X), _zero(5), _zero(7)]))
            tables[pipeline] = [(r.condition, r.seed, r.success, r.steps) for g in groups for rs in w.run_group(g) for r in rs]
            w.close()
            assert torch.get_num_threads() == 2  # restored after every group
            assert set(threads_seen) == ({1} if pipeline else {2})
            assert sorted(set(built)) == ([3, 4, 5] if pipeline else [6, 9])  # exact halves, no padded batch
        assert tables[False] == tables[True]
    finally:
        torch.set_num_threads(before)


def test_a_copied_run_keeps_its_trial_database_and_a_changed_sae_is_refused(tmp_path):
    """SAE identities are pinned by content: the folder part (absolute in older databases, relative to the run now)
    may differ, the hash may not."""
    import shutil

    from eventsae.experiments.context import sae_identity

    run = tmp_path / "a" / "run"
    folder = run / "sae" / SITE
    folder.mkdir(parents=True)
    (folder / "config.json").write_text("{}")
    (folder / "sae.safetensors").write_bytes(b"weights")
    ident = sae_identity(run, SITE)
    assert ident.startswith(f"sae/{SITE}:")
    absolute = f"{folder}:{ident.rsplit(':', 1)[1]}"  # what older databases stored
    p = db_path(run)
    with TrialDB.open(p, toy_engine(n_seeds=2).model_copy(update={"saes": {SITE: absolute}})) as db:
        # one trial, so the database pins its engine config (an empty one is re-pinned by the next opener)
        db.conn.execute("INSERT INTO trials (condition, task, seed, variation, success, steps) VALUES ('c', 't', 0, 0, 1, 1)")
    copy = tmp_path / "b" / "run"
    shutil.copytree(run, copy)
    assert sae_identity(copy, SITE) == ident
    with TrialDB.open(db_path(copy), toy_engine(n_seeds=2).model_copy(update={"saes": {SITE: ident}})) as db:
        assert db.engine.saes[SITE] == ident  # the caller's (copied) folder, not the stored one
    (copy / "sae" / SITE / "sae.safetensors").write_bytes(b"retrained")
    with pytest.raises(RunDirError, match="keys differ: saes"):
        TrialDB.open(db_path(copy), toy_engine(n_seeds=2).model_copy(update={"saes": {SITE: sae_identity(copy, SITE)}}))


def test_an_engine_max_steps_beyond_the_envs_horizon_stops_at_the_horizon(tmp_path):
    """A study's max_steps above a task's own horizon (pick-place's 58 under 60) caps, as record's does; the env
    refuses a step past its horizon, so running the engine's count would fail the group."""
    import functools

    from eventsae.experiments.toy import make_toy_env

    f = factories()
    f["env_factory"] = functools.partial(make_toy_env, max_steps=5, speed=0.0)  # never reaches: every trial runs out
    run_trials(db_path(tmp_path), toy_engine(n_seeds=4, batch_size=4, max_steps=40), [_zero(3)], progress=False, **f)
    with TrialDB.open(db_path(tmp_path)) as db:
        df = db.trials()
    assert len(df) == 8 and not df["success"].any() and (df["steps"] == 5).all()

import json

import numpy as np
import pandas as pd
import pytest

from eventsae import rundir
from eventsae.layout import RunLayout
from eventsae.ranking.codes import AggregationConfig, CodesStore, write_codes
from eventsae.ranking.scoring import (
    RankConfig,
    RankingResult,
    make_rankings,
    matched_random,
    overlap_table,
    prepare_events,
    random_alive,
    rank,
    reference_scores,
    score_features,
    templates,
    truncated_templates,
)
from eventsae.rundir import RunDirError

W = 5


def _codes_from(tmp_path, episodes, **kw):
    return CodesStore(write_codes(tmp_path / "codes", episodes, **kw))


def _ev(rows):
    return pd.DataFrame(rows, columns=["episode", "task", "t", "cluster", "recurring"])


def test_templates_are_centred_unit_and_shaped():
    q = templates(W)
    np.testing.assert_allclose(q.sum(axis=1), 0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1)
    assert np.argmax(q[0]) == W  # pulse peaks at delta = 0
    assert (q[1, :W] < 0).all() and (q[1, W:] > 0).all()  # step-up: -1 before, +1 from delta = 0
    np.testing.assert_allclose(q[2], -q[1])


def _literal_A(z, starts, lengths, events, w, feature, edge="clamp"):
    """Triple loop over events, templates and offsets: Eq. (per-event-score) and (score-matrix) verbatim; with
    edge="truncate" the sums (and the window mean) run over the offsets inside the episode only."""
    d = np.arange(-w, w + 1)
    raw = [1 - np.abs(d) / (w + 1), np.where(d < 0, -1.0, 1.0), -np.where(d < 0, -1.0, 1.0)]
    qs = []
    for q in raw:
        q = q - q.mean()
        qs.append(q / np.sqrt((q ** 2).sum()))
    out = {}
    for (task, cl), grp in events.groupby(["task", "cluster"]):
        per_episode = []
        for e, g in grp.groupby("episode"):
            best = -np.inf
            for q in qs:
                vals = []
                for t in g["t"]:
                    if edge == "truncate":
                        inside = [(dd, qq) for dd, qq in zip(d, q) if 0 <= t + dd <= lengths[e] - 1]
                        win = [z[starts[e] + t + dd, feature] for dd, _ in inside]
                        qv = [qq for _, qq in inside]
                    else:
                        win = [z[starts[e] + min(max(t + dd, 0), lengths[e] - 1), feature] for dd in d]
                        qv = list(q)
                    mean = sum(win) / len(win)
                    vals.append(max(sum((x - mean) * qq for x, qq in zip(win, qv)), 0.0))
                best = max(best, sum(vals) / len(vals))
            per_episode.append(best)
        out[(task, cl)] = sum(per_episode) / len(per_episode)
    return out


@pytest.mark.parametrize("edge", ["truncate", "clamp", "drop"])
def test_fast_scores_match_reference_and_literal_formula(tmp_path, edge):
    rng = np.random.default_rng(0)
    m = 37
    eps = {}
    for e in range(7):
        T = int(rng.integers(20, 40))
        z = np.where(rng.random((T, m)) < 0.3, rng.gamma(2.0, 1.0, (T, m)), 0.0).astype(np.float32)
        eps[e] = z
    rows = []
    for e, z in eps.items():
        task = "a" if e < 4 else "b"
        for _ in range(int(rng.integers(2, 6))):
            rows.append((e, task, int(rng.integers(0, len(z))), f"{task}{int(rng.integers(0, 3))}", True))
    rows.append((0, "a", 3, "a-rare", False))  # non-recurring: ignored
    events = _ev(rows)
    codes = _codes_from(tmp_path, eps, step_chunk=16, feature_chunk=8)
    prep = prepare_events(events, codes, w=W, edge=edge, block_steps=50)
    assert len(prep.blocks) > 2
    s = score_features(codes, prep, w=W, block_features=8, event_batch=3, inner_features=3, workers=2)
    z = codes.read(0, codes.n_steps)
    starts = dict(zip(codes.episodes["episode"], codes.episodes["start"]))
    lengths = dict(zip(codes.episodes["episode"], codes.episodes["length"]))
    ref = reference_scores(z, starts, lengths, events[events["recurring"]], w=W, edge=edge)
    assert [tuple(x) for x in s.clusters[["task", "cluster"]].itertuples(index=False)] == ref["keys"]
    np.testing.assert_allclose(s.A, ref["A"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(s.B, ref["B"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(s.R_event, ref["R_event"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(s.R_window, ref["R_window"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(s.R_task, ref["R_task"], rtol=1e-5)
    np.testing.assert_allclose(s.rate, (z > 0).mean(axis=0))  # the firing rate, from the same tiles
    assert np.array_equal(s.rate > 0, s.alive)
    if edge in ("clamp", "truncate"):
        lit = _literal_A(z, starts, lengths, events[events["recurring"]], W, feature=5, edge=edge)
        for r, key in enumerate(ref["keys"]):
            assert s.A[r, 5] == pytest.approx(lit[key], rel=1e-5, abs=1e-6)
        n_edge = prep.n_clamped_edge if edge == "clamp" else prep.n_truncated_edge
        assert n_edge > 0 and prep.n_dropped_edge == 0 and prep.n_clamped_edge + prep.n_truncated_edge == n_edge
        assert (prep.event_templates is None) == (edge == "clamp")
    else:
        assert prep.n_dropped_edge > 0
        assert len(prep.table) == int((events["recurring"]).sum()) - prep.n_dropped_edge


def _planted(T=60, n_eps=6, seed=0):
    """Episodes with two clusters (c_early at t=15, c_late at t=40) and planted feature shapes."""
    rng = np.random.default_rng(seed)
    names = ["pulse", "step_up", "step_down", "constant", "noise", "plateau", "dead"]
    eps = {}
    for e in range(n_eps):
        z = np.zeros((T, len(names)), np.float32)
        t = np.arange(T)
        for te in (15, 40):
            z[:, 0] += np.exp(-0.5 * ((t - te) / 1.0) ** 2) * 2.0  # pulse at each event
            z[:, 1] += (t >= te) * 1.0  # staircase: step-up at each event
            z[:, 2] += (t < te) * 1.0  # step-down at each event
        z[:, 3] = 3.0  # constant high
        z[:, 4] = rng.gamma(1.0, 0.1, T)  # noise
        z[:, 5] = np.where(np.abs(t - 40) <= 12, 1.5, 0.0)  # wide plateau around c_late: flat inside the window
        eps[e] = z
    rows = [(e, "task", te, c, True) for e in range(n_eps) for te, c in ((15, "c_early"), (40, "c_late"))]
    return names, eps, _ev(rows)


@pytest.mark.parametrize("workers", [1, 2])
def test_score_features_reports_progress_through_a_plain_callback(tmp_path, workers):
    _, eps, events = _planted()
    codes = _codes_from(tmp_path, eps, step_chunk=16, feature_chunk=2)
    prep = prepare_events(events, codes, w=W, block_steps=100)
    calls = []
    s = score_features(codes, prep, w=W, block_features=2, workers=workers, progress=lambda done, total: calls.append((done, total)))
    total = len(prep.blocks) * 4  # 7 features in blocks of 2
    assert calls == [(i, total) for i in range(1, total + 1)]
    quiet = score_features(codes, prep, w=W, block_features=2, workers=workers)
    np.testing.assert_array_equal(s.A, quiet.A)


def test_each_ranking_orders_planted_shapes_by_its_formula(tmp_path):
    names, eps, events = _planted()
    codes = _codes_from(tmp_path, eps)
    prep = prepare_events(events, codes, w=W)
    s = score_features(codes, prep, w=W)
    f = {n: i for i, n in enumerate(names)}
    ev_order = list(np.argsort(-s.R_event))
    # Event-aligned: the temporal shapes beat every magnitude-only feature; constant and plateau score 0.
    for shape in ("pulse", "step_up", "step_down"):
        for other in ("constant", "noise", "plateau", "dead"):
            assert s.R_event[f[shape]] > s.R_event[f[other]] + 0.5, (shape, other)
    assert s.R_event[f["constant"]] == pytest.approx(0, abs=1e-6)
    assert s.R_event[f["plateau"]] == pytest.approx(0, abs=1e-6)
    assert set(ev_order[:3]) == {f["pulse"], f["step_up"], f["step_down"]}
    # Task-mean: the constant feature is on top.
    assert int(np.argmax(s.R_task)) == f["constant"]
    # Window-mean: magnitude near events; the constant (3.0) beats the staircases (1 and 2 near the events).
    assert int(np.argmax(s.R_window)) == f["constant"]
    assert s.R_window[f["plateau"]] > s.R_window[f["noise"]]
    # Alive: the dead feature is excluded everywhere.
    assert not s.alive[f["dead"]]
    ranks = make_rankings(s, k=2, seed=0)
    assert f["dead"] not in sum(ranks.values(), [])
    assert ranks["task_mean"][0] == f["constant"]


def test_window_mean_weights_clusters_by_size_event_aligned_uniformly(tmp_path):
    """g_big lives in the 3-event cluster, g_small in the 1-event cluster, with equal shape and size."""
    T = 80
    big_t, small_t = (10, 30, 50), (70,)
    eps = {}
    for e in range(4):
        z = np.zeros((T, 4), np.float32)
        for te in big_t:
            z[te, 0] = 1.0  # pulse in the big cluster
            z[te - 2 : te + 3, 2] = 1.0  # window activation in the big cluster
        for te in small_t:
            z[te, 1] = 1.0
            z[te - 2 : te + 3, 3] = 1.0
        eps[e] = z
    rows = [(e, "t", te, "big", True) for e in range(4) for te in big_t] + \
           [(e, "t", te, "small", True) for e in range(4) for te in small_t]
    codes = _codes_from(tmp_path, eps)
    s = score_features(codes, prepare_events(_ev(rows), codes, w=W), w=W)
    assert s.R_event[0] == pytest.approx(s.R_event[1], rel=1e-6)  # clusters averaged uniformly
    assert s.R_window[2] == pytest.approx(3 * s.R_window[3], rel=1e-6)  # weights n_r = 12 vs 4
    assert s.B[0, 2] == pytest.approx(s.B[1, 3])  # same cluster-level score


def test_episodes_weighted_equally_and_best_template_per_episode(tmp_path):
    T = 60
    eps = {e: np.zeros((T, 4), np.float32) for e in range(2)}
    rows = [(0, "t", te, "c", True) for te in (10, 25, 40)] + [(1, "t", 30, "c", True)]
    for te in (10, 25, 40):
        eps[0][te, 0] = 1.0  # f0: pulses at all three events of episode 0
    eps[1][30, 1] = 1.0  # f1: one pulse at the single event of episode 1
    eps[0][:, 2] = np.r_[np.zeros(10), np.ones(15), np.full(15, 2), np.full(20, 3)]  # f2: up-steps in ep 0 ...
    eps[1][:, 2] = np.r_[np.ones(30), np.zeros(30)]  # ... and a step-down in ep 1
    eps[0][:, 3] = eps[0][:, 2]
    eps[1][:, 3] = np.r_[np.zeros(30), np.ones(30)]  # f3: up-steps in both episodes
    codes = _codes_from(tmp_path, eps)
    s = score_features(codes, prepare_events(_ev(rows), codes, w=W), w=W)
    assert s.A[0, 0] == pytest.approx(s.A[0, 1], rel=1e-6)  # 3 events of ep 0 count as much as 1 event of ep 1
    assert s.A[0, 2] == pytest.approx(s.A[0, 3], rel=1e-6)  # best template chosen per episode


def test_random_alive_excludes_and_is_seeded():
    alive = np.zeros(100, bool)
    alive[:60] = True
    exclude = set(range(10))
    a = random_alive(alive, exclude, 5, seed=1)
    assert a == random_alive(alive, exclude, 5, seed=1)
    assert a != random_alive(alive, exclude, 5, seed=2)
    draws = set().union(*(random_alive(alive, exclude, 5, seed=s) for s in range(200)))
    assert draws == set(range(10, 60))  # uniform over the pool, never excluded or dead
    with pytest.raises(ValueError, match="only 0 alive"):
        random_alive(alive, set(range(60)), 1, seed=0)


def _planted_usage(m=2000, seed=0):
    """Code mass log-uniform over 1e-4..1 and firing rate uniform over 0.01..0.9, independent; a tenth of the features dead."""
    rng = np.random.default_rng(seed)
    mass = 10 ** rng.uniform(-4, 0, m)
    rate = rng.uniform(0.01, 0.9, m)
    alive = np.ones(m, bool)
    alive[rng.choice(m, m // 10, replace=False)] = False
    mass[~alive], rate[~alive] = 0.0, 0.0
    return mass, rate, alive


def _standardised_distance(mass, rate, alive, a, b):
    """Distance of features a and b in (log mass, rate), each standardised over the alive features."""
    u, v = np.log(mass[alive]), rate[alive]
    return np.hypot((np.log(mass[a]) - np.log(mass[b])) / u.std(), (rate[a] - rate[b]) / v.std())


def test_matched_random_picks_features_of_the_targets_mass_and_rate():
    mass, rate, alive = _planted_usage()
    alive_idx = np.flatnonzero(alive)
    targets = [int(alive_idx[i]) for i in (3, 50, 120, 200, 333, 1500)]
    informed = set(targets) | {int(alive_idx[7]), int(alive_idx[8])}
    picks = matched_random(mass, rate, alive, targets, informed, seed=0)
    assert len(set(picks)) == len(targets) and not set(picks) & informed and alive[picks].all()
    assert picks == matched_random(mass, rate, alive, targets, informed, seed=0)
    matched = np.array([_standardised_distance(mass, rate, alive, t, p) for t, p in zip(targets, picks)])
    uniform = random_alive(alive, informed, len(targets), seed=0)
    unmatched = np.array([_standardised_distance(mass, rate, alive, t, p) for t, p in zip(targets, uniform)])
    # the closeness check: every pick near its target; uniform random-alive picks fail the same check
    assert matched.max() < 0.3, matched
    assert not unmatched.max() < 0.3 and unmatched.mean() > 5 * matched.mean(), (matched, unmatched)
    assert np.abs(np.log10(mass[picks] / mass[targets])).max() < 0.3 and np.abs(rate[picks] - rate[targets]).max() < 0.08
    # random among the nearest: over seeds a target gets several picks, all among its 5 nearest free features
    pool = np.setdiff1d(alive_idx, sorted(informed))
    near = pool[np.argsort([_standardised_distance(mass, rate, alive, targets[2], f) for f in pool])[:5]]
    firsts = {matched_random(mass, rate, alive, targets[2:3], informed, seed=s)[0] for s in range(60)}
    assert firsts == set(near.tolist())


def test_matched_random_validates():
    mass, rate, alive = _planted_usage(m=20)
    alive_idx = np.flatnonzero(alive)
    with pytest.raises(ValueError, match="remain after the exclusions"):
        matched_random(mass, rate, alive, [int(alive_idx[0])], set(alive_idx.tolist()), seed=0)
    with pytest.raises(ValueError, match="out of range"):
        matched_random(mass, rate, alive, [20], set(), seed=0)
    with pytest.raises(ValueError, match="alike"):
        matched_random(mass, rate[:-1], alive, [0], set(), seed=0)
    # the picks of one call are distinct even when every target is the same feature
    picks = matched_random(mass, rate, alive, [int(alive_idx[0])] * 5, {int(alive_idx[0])}, seed=1)
    assert len(set(picks)) == 5


def test_overlap_table():
    ranks = {"event_aligned": [1, 2, 3, 4], "window_mean": [3, 4, 5, 6], "task_mean": [3, 4, 5, 7], "random_alive": [8, 9, 10, 11]}
    ov = overlap_table(ranks).iloc[0]
    assert ov["Event-aligned ∩ Window-mean"] == 50.0
    assert ov["Window-mean ∩ Task-mean"] == 75.0
    assert ov["Event-aligned ∩ Random-alive"] == 0.0


def test_rank_stage_writes_outputs_and_validates(tmp_path, events_writer):
    names, eps, events = _planted()
    agg = AggregationConfig()
    write_codes(RunLayout(tmp_path).codes("backbone.blocks.0.hook_resid_post", agg.tag), eps)
    events_writer(tmp_path, pd.concat([events, _ev([(0, "task", 2, "c_rare", False)])]),
                  labels={"c_early": {"phrase": "approach the block", "phase": "approach"}})
    cfg = RankConfig(site="backbone.blocks.0.hook_resid_post", k=2, heatmap_features=4)
    out = rank(tmp_path, cfg, progress=False)
    res = RankingResult.open(out)
    assert set(res.rankings["event_aligned"]) <= {0, 1, 2}
    assert res.A.shape == (2, len(names))
    assert not set(res.rankings["random_alive"]) & set(sum((res.rankings[k] for k in ("event_aligned", "window_mean", "task_mean")), []))
    heat = pd.read_csv(out / "heatmap.csv")
    assert list(heat["cluster"]) == ["c_early", "c_late"] and heat.loc[0, "phase"] == "approach"
    assert heat.shape[1] == 6 + 4
    assert (out / "overlap.md").read_text().startswith("| Event-aligned")
    summary = json.loads((out / "COMPLETE.json").read_text())
    assert summary["n_events_not_recurring"] == 1 and summary["n_clusters"] == 2
    assert rank(tmp_path, cfg, progress=False) == out  # complete: skipped
    z = np.concatenate([eps[e] for e in sorted(eps)])
    np.testing.assert_allclose(res.firing_rate(), (z > 0).mean(axis=0))
    np.testing.assert_allclose(pd.read_parquet(out / "features.parquet")["rate"], res.rate)
    # rankings written before firing rates were recorded open without them, and asking for them says what to do
    with np.load(out / "scores.npz") as f:
        old = {k: f[k] for k in f.files if k != "rate"}
    np.savez(out / "scores.npz", **old)
    assert not rundir.is_complete(out)  # a changed output: the stage is no longer complete ...
    marker = json.loads((out / "COMPLETE.json").read_text())
    marker.pop(rundir.FINGERPRINTS)  # ... unless its marker predates fingerprints, as old rankings' do
    (out / "COMPLETE.json").write_text(json.dumps(marker))
    before = RankingResult.open(out)
    assert before.rate is None and before.rankings == res.rankings
    with pytest.raises(RunDirError, match="re-run `eventsae rank"):
        before.firing_rate()
    with pytest.raises(RunDirError, match="different config"):
        rank(tmp_path, cfg.model_copy(update={"k": 3}), progress=False)


def test_events_must_match_codes(tmp_path):
    _, eps, events = _planted()
    codes = _codes_from(tmp_path, eps)
    with pytest.raises(RunDirError, match=r"episodes \[99\]"):
        prepare_events(pd.concat([events, _ev([(99, "task", 3, "c_late", True)])]), codes, w=W)
    with pytest.raises(RunDirError, match="t=500"):
        prepare_events(pd.concat([events, _ev([(0, "task", 500, "c_late", True)])]), codes, w=W)
    with pytest.raises(RunDirError, match="codes"):
        rank(tmp_path / "other", RankConfig(site="backbone.blocks.0.hook_resid_post"), progress=False)


def test_half_scores_equal_the_formulas_on_the_half_alone(tmp_path):
    """The split-half re-averages equal the Appendix D formulas applied to the half's events and episodes alone."""
    from eventsae.ranking.stability import half_scores

    rng = np.random.default_rng(3)
    m, eps, rows = 23, {}, []
    for e in range(8):
        T = int(rng.integers(25, 45))
        eps[e] = np.where(rng.random((T, m)) < 0.3, rng.gamma(2.0, 1.0, (T, m)), 0.0).astype(np.float32)
        task = "a" if e < 4 else "b"
        for _ in range(int(rng.integers(2, 5))):
            rows.append((e, task, int(rng.integers(0, T)), f"{task}{int(rng.integers(0, 3))}", True))
    events = _ev(rows)
    codes = _codes_from(tmp_path, eps, step_chunk=16, feature_chunk=8)
    prep = prepare_events(events, codes, w=W, block_steps=60)
    s = score_features(codes, prep, w=W, block_features=8, event_batch=3, inner_features=3, keep_groups=True)
    episodes, means = codes.episode_means()
    lengths = codes.episodes.set_index("episode").loc[episodes, "length"].to_numpy()
    half = np.isin(episodes, [0, 2, 5, 7])
    got = half_scores(s, prep, means * lengths[:, None], lengths, episodes, half)
    z = codes.read(0, codes.n_steps)
    starts = dict(zip(codes.episodes["episode"], codes.episodes["start"]))
    lens = dict(zip(codes.episodes["episode"], codes.episodes["length"]))
    ref = reference_scores(z, starts, lens, events[events["episode"].isin([0, 2, 5, 7])], w=W)
    np.testing.assert_allclose(got["event_aligned"], ref["R_event"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got["window_mean"], ref["R_window"], rtol=1e-5, atol=1e-6)
    z_half = np.concatenate([eps[e] for e in (0, 2, 5, 7)])
    np.testing.assert_allclose(got["task_mean"], z_half.mean(axis=0), rtol=1e-5)
    with pytest.raises(ValueError, match="keep_groups"):
        half_scores(score_features(codes, prep, w=W), prep, means, lengths, episodes, half)


def test_split_half_stability_is_high_for_a_planted_feature_and_low_for_noise(tmp_path, events_writer):
    """A pulse planted at every event of every episode tops event-aligned in every half (agreement 1); with the
    pulse taken out, event-aligned's top-3 among pure-noise features changes from half to half (a control that
    fails), while a constant high feature keeps task-mean's top-1 stable either way."""
    rng = np.random.default_rng(0)
    site = "backbone.blocks.0.hook_resid_post"
    agg = AggregationConfig()

    def run(planted: bool, root):
        m, T, eps, rows = 40, 50, {}, []
        for e in range(16):
            task = "t0" if e < 8 else "t1"
            z = (rng.random((T, m)) < 0.3) * rng.gamma(1.0, 0.3, (T, m))
            t = np.arange(T)
            for te in (12, 33):
                if planted:
                    z[:, 0] += 3.0 * np.exp(-0.5 * (t - te) ** 2)
                rows.append((e, task, te, f"{task}-c{te}", True))
            z[:, 1] += 5.0
            eps[e] = z.astype(np.float32)
        write_codes(RunLayout(root).codes(site, agg.tag), eps)
        events_writer(root, _ev(rows))
        out = rank(root, RankConfig(site=site, k=1 if planted else 3, stability_splits=20), progress=False)
        return pd.read_csv(out / "stability.csv").set_index("ranking")

    stab = run(True, tmp_path / "planted")
    paper = ["event_aligned", "window_mean", "task_mean"]
    assert list(stab.index) == [*paper, "attribution"] and (stab.loc[paper, "n_splits"] == 20).all()
    assert stab.loc["event_aligned", "agreement"] == 1.0 and stab.loc["task_mean", "agreement"] == 1.0
    # a run without an action-space attribution: its row says so, with no agreement made up
    assert stab.loc["attribution", "n_splits"] == 0 and np.isnan(stab.loc["attribution", "agreement"])
    assert "not applicable" in stab.loc["attribution", "note"]
    noise = run(False, tmp_path / "noise")
    assert noise.loc["event_aligned", "agreement"] < 0.6


def test_rank_reruns_when_a_marked_complete_folder_lost_an_output(tmp_path, events_writer):
    """The COMPLETE marker alone does not make the rankings complete: a deleted or emptied output is written again."""
    from eventsae.layout import RunLayout
    from eventsae.pipeline import get_stage
    from eventsae.ranking.scoring import missing_outputs

    _, eps, events = _planted()
    site = "backbone.blocks.0.hook_resid_post"
    write_codes(RunLayout(tmp_path).codes(site, AggregationConfig().tag), eps)
    events_writer(tmp_path, events)
    cfg = RankConfig(site=site, k=2, edge="clamp")  # the edge rule the study's stage config below names
    out = rank(tmp_path, cfg, progress=False)
    first = RankingResult.open(out).rankings
    assert missing_outputs(out, cfg.stability_splits) == []
    for name in ("scores.npz", "stability.csv"):
        (out / name).unlink()
        assert missing_outputs(out, cfg.stability_splits) == [name]
        rank(tmp_path, cfg, progress=False)
        assert (out / name).stat().st_size > 0 and RankingResult.open(out).rankings == first
    (out / "rankings.json").write_text("")  # truncated to nothing
    assert missing_outputs(out) == ["rankings.json"]
    st = get_stage("rank")
    stage_cfg = st.config_class()(sites=[site], k=2, w=5, edge="clamp", seed=0, heatmap_features=4)
    assert not st.is_done(RunLayout(tmp_path), stage_cfg)  # the study's skip looks at the files too
    rank(tmp_path, cfg, progress=False)
    assert RankingResult.open(out).rankings == first


def _end_of_episode(T=30, n_eps=6, t_event=27):
    """Episodes of T steps with one recurring event at t_event, within w of the end (its window runs 2 steps past
    it), and three features: a pulse at the event (the event-locked feature), a spike at the episode's last step
    only (a feature of the episode's end, e.g. of success, 2 steps after the event) and a constant."""
    eps = {}
    for e in range(n_eps):
        z = np.zeros((T, 3), np.float32)
        z[t_event, 0] = 1.0
        z[T - 1, 1] = 1.0
        z[:, 2] = 0.5
        eps[e] = z
    return eps, _ev([(e, "task", t_event, "c_end", True) for e in range(n_eps)])


def test_truncated_edge_window_scores_a_pulse_near_the_end_by_the_in_episode_formula(tmp_path):
    """An event 3 steps before the end: truncation scores each feature on its 8 in-episode steps by the paper's
    formula, so the event-locked pulse outranks a spike at the episode's last step; repeating the last step (clamp)
    turns that spike into a 4-step plateau, which the step-up template reads as a step, and ranks it first."""
    T, t_event = 30, 27
    eps, events = _end_of_episode(T=T, t_event=t_event)
    codes = _codes_from(tmp_path, eps)
    q = templates(W)
    inside = slice(0, W + 1 + (T - 1 - t_event))  # offsets -w .. +2
    s = {}
    for edge in ("truncate", "clamp"):
        prep = prepare_events(events, codes, w=W, edge=edge)
        s[edge] = score_features(codes, prep, w=W)
    # truncate: a unit pulse at d = 0 (resp. d = 2) scores max over templates of q(d) - mean over the valid d of q
    pulse_at = lambda d: max(float(q[k, W + d] - q[k, inside].mean()) for k in range(3))  # noqa: E731
    assert s["truncate"].A[0, 0] == pytest.approx(pulse_at(0), rel=1e-6)
    assert s["truncate"].A[0, 1] == pytest.approx(pulse_at(2), rel=1e-6)
    assert s["truncate"].A[0, 2] == pytest.approx(0.0, abs=1e-6)  # a constant has no shape
    assert np.argmax(q[:, W] - q[:, inside].mean(axis=1)) == 0  # the pulse's best template is the pulse
    # window mean over the 8 in-episode steps, not over 11 steps of which 4 repeat the last one
    assert s["truncate"].B[0, 0] == pytest.approx(1 / 8) and s["truncate"].B[0, 1] == pytest.approx(1 / 8)
    assert s["clamp"].B[0, 1] == pytest.approx(4 / 11)
    # the rankings: truncation puts the event-locked pulse first, the padding the end-of-episode spike
    assert s["truncate"].R_event[0] > s["truncate"].R_event[1]
    assert s["clamp"].R_event[1] > s["clamp"].R_event[0]
    assert s["clamp"].R_event[1] > 2 * s["truncate"].R_event[1]  # the padding's step-up, well above the truncated
    # an interior event scores as before: the same pulse in longer episodes, whose end lies past the window
    long_eps, long_events = _end_of_episode(T=40, t_event=t_event)
    long_codes = _codes_from(tmp_path / "long", long_eps)
    a_far = {edge: score_features(long_codes, prepare_events(long_events, long_codes, w=W, edge=edge), w=W).A[0]
             for edge in ("truncate", "clamp")}
    np.testing.assert_allclose(a_far["truncate"], a_far["clamp"], rtol=1e-6)
    assert a_far["truncate"][0] == pytest.approx(float(q[0, W]), rel=1e-6) and a_far["truncate"][1] == 0.0
    a_far = {k: v[0] for k, v in a_far.items()}
    # truncation weighs the window by the part of the template inside the episode: less than the whole pulse
    assert s["truncate"].A[0, 0] < a_far["truncate"]


def test_truncated_templates_at_the_first_step_and_the_default_rule(tmp_path, events_writer):
    """A window at the episode's first step has nothing before it: the step templates are constant on its valid part
    and score 0 (clamping would compare the event with copies of itself). Truncation is the default of the rank
    stage, which then ranks the end-of-episode example's event-locked pulse first and counts the truncated events."""
    valid = np.zeros((1, 2 * W + 1), bool)
    valid[0, W:] = True  # t = 0: offsets 0..w inside
    tq = truncated_templates(W, valid)[0]
    np.testing.assert_allclose(tq[1:3], 0.0, atol=1e-12)  # step-up, step-down: constant on the valid part
    np.testing.assert_allclose(tq[:, :W], 0.0)  # nothing outside the episode
    assert tq[3].sum() == pytest.approx(1.0) and tq[3, W:] == pytest.approx(1 / (W + 1))
    assert tq[0].sum() == pytest.approx(0.0, abs=1e-12)  # the pulse, re-centred over the valid part
    assert RankConfig(site="s").edge == "truncate"
    site = "backbone.blocks.0.hook_resid_post"
    end_eps, end_events = _end_of_episode()
    write_codes(RunLayout(tmp_path).codes(site, AggregationConfig().tag), end_eps)
    events_writer(tmp_path, end_events)
    out = rank(tmp_path, RankConfig(site=site, k=1, stability_splits=0), progress=False)
    assert RankingResult.open(out).rankings["event_aligned"] == [0]
    done = json.loads((out / "COMPLETE.json").read_text())
    assert done["n_events_truncated_edge"] == 6 and done["n_events_clamped_edge"] == 0


def test_rank_reads_a_complete_attribution_and_halves_it_for_stability(tmp_path, events_writer):
    """With ``<run>/attribution/<site>`` complete, rank adds the attribution ranking (the top-K of the mean per-row
    action change), keeps its rows in scores.npz and re-averages them over each half's episodes for its stability
    row; rankings made before the attribution are made again once it is there."""
    from eventsae.io import atomic_write_npz
    from eventsae.layout import RunLayout
    from eventsae.ranking.scoring import RankingResult

    _, eps, events = _planted()
    site = "backbone.blocks.0.hook_resid_post"
    write_codes(RunLayout(tmp_path).codes(site, AggregationConfig().tag), eps)
    events_writer(tmp_path, events)
    out = rank(tmp_path, RankConfig(site=site, k=1, stability_splits=6), progress=False)
    assert "attribution" not in json.loads((out / "rankings.json").read_text())
    m = next(iter(eps.values())).shape[1]
    rng = np.random.default_rng(0)
    episodes = np.repeat(sorted(eps), 4)
    rows = rng.random((episodes.size, m)).astype(np.float32) * 0.1
    rows[:, 3] += 1.0
    rows[:, 5] += 0.6
    folder = RunLayout(tmp_path).attribution(site)
    alive = CodesStore(RunLayout(tmp_path).codes(site, AggregationConfig().tag)).alive  # the features the codes call alive
    atomic_write_npz(folder / "attribution.npz", score=rows.mean(0), rows=rows, episode=episodes, t=np.zeros_like(episodes),
                     alive=alive)
    rundir.mark_complete(folder, {"measure": "kl", "n_rows": int(episodes.size), "n_features": m, "seconds": 1.5},
                         outputs=[folder / "attribution.npz"])
    out = rank(tmp_path, RankConfig(site=site, k=1, stability_splits=6), progress=False)
    rk = RankingResult.open(out)
    assert rk.rankings["attribution"] == [3] and rk.attribution_info["measure"] == "kl"
    assert rk.attribution is not None and rk.attribution.values.shape == rows.shape
    assert rk.rankings["random_alive"] != [3]
    stab = pd.read_csv(out / "stability.csv").set_index("ranking")
    assert stab.loc["attribution", "n_splits"] == 6 and stab.loc["attribution", "agreement"] == 1.0
    assert pd.read_parquet(out / "features.parquet")["attribution"].idxmax() == 3
    # an attribution of other features (another SAE's) is left out rather than ranked
    atomic_write_npz(folder / "attribution.npz", score=rows.mean(0), rows=rows, episode=episodes, t=np.zeros_like(episodes),
                     alive=~alive)
    rundir.mark_complete(folder, {"measure": "kl"}, outputs=[folder / "attribution.npz"])
    out = rank(tmp_path, RankConfig(site=site, k=1, stability_splits=6), progress=False)
    assert "attribution" not in json.loads((out / "rankings.json").read_text())
    # the attribution deleted: the rankings' input is gone, so they are made again without it
    (folder / "attribution.npz").unlink()
    out = rank(tmp_path, RankConfig(site=site, k=1, stability_splits=6), progress=False)
    assert "attribution" not in json.loads((out / "rankings.json").read_text())

"""``eventsae demo``: profiles, config checks, and the whole pipeline on tiny policies in Meta-World."""

import importlib.util
import json
import os
import shutil
from pathlib import Path

import pandas as pd
import pytest

from eventsae import rundir
from eventsae.config import ExperimentSettings, PolicyPlan, PrimaryContrast, RecordSettings, StudyConfig
from eventsae.pipeline import STAGE_NAMES as STAGES
from eventsae.rundir import RunDirError
from eventsae.study import PROFILES, load_config, profile_config, run_demo, stage_done

TASKS = ["reach-v3", "drawer-open-v3"]


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_profiles_follow_the_protocols():
    quick, paper = profile_config("quick"), profile_config("paper")
    assert [p.policy for p in quick.policies] == [p.policy for p in paper.policies] == ["token-vla", "flow-vla"]
    assert {p.policy: p.k for p in paper.policies} == {"token-vla": 5, "flow-vla": 3}
    assert paper.record.episodes_per_task == paper.experiments.episodes_per_task == 50
    assert paper.experiments.alphas == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert paper.experiments.joint_dropout_features == 16 and paper.experiments.joint_dropout_seeds == [0, 1, 2]
    assert paper.experiments.joint_dropout_dose_fractions == []  # the dose response is this project's addition
    assert quick.experiments.joint_dropout_dose_fractions == profile_config("standard").experiments.joint_dropout_dose_fractions == [0.25]
    assert paper.sae == {}  # SAE sizes and steps from the paper's rules (eventsae.sae.config)
    assert quick.record.episodes_per_task < paper.record.episodes_per_task
    assert quick.experiments.episodes_per_task < paper.experiments.episodes_per_task
    assert sum(len(p.sites) for p in quick.policies) < sum(len(p.sites) for p in paper.policies)
    assert all(p.k < q.k for p, q in zip(quick.policies, paper.policies))
    with pytest.raises(ValueError, match="unknown profile"):
        profile_config("huge")


def test_profiles_trial_every_task_with_the_power_they_claim():
    """The profile docstring's power statements, for the two-sided test the tables run, with 10% reverse flips."""
    from eventsae.envs.suites import get_suite
    from eventsae.stats import detectable_drop

    for name, drop in (("quick", 0.315), ("standard", 0.22), ("paper", 0.075)):
        cfg = profile_config(name)
        n_tasks = len(get_suite(cfg.suite))
        assert cfg.tasks is None and cfg.experiments.tasks is None  # trials on every task the rankings come from
        n = n_tasks * cfg.experiments.episodes_per_task
        got = [detectable_drop(n, round(sr * n), reverse_rate=0.1) for sr in (0.5, 0.75, 1.0)]
        assert max(got) <= drop < max(got) + 0.01, (name, got)  # the stated figure is the design's, not a bound
        assert {p.policy: p.token_kind for p in cfg.policies}["token-vla"] == "predicts_action"
        prim = cfg.experiments.primary
        assert prim is not None and (prim.policy, prim.site, prim.ranking, prim.against) == (
            "token-vla", "backbone.blocks.3.hook_resid_post", "event_aligned", "task_mean")
        assert cfg.policies[0].sites[0] == prim.site  # the declared site is listed first: the default intervention site


def test_primary_contrast_is_checked_against_the_study():
    from pydantic import ValidationError

    from eventsae.experiments.study_runner import enabled_experiments
    from eventsae.study import TOKEN_SITES

    cfg = profile_config("quick").model_dump(mode="json")
    cfg["experiments"]["primary"]["site"] = "backbone.blocks.2.hook_resid_post"
    with pytest.raises(ValidationError, match="not among token-vla's sites"):
        StudyConfig(**cfg)
    cfg["experiments"]["primary"] = {"policy": "nope", "site": "x"}
    with pytest.raises(ValidationError, match="not a policy label"):
        StudyConfig(**cfg)
    cfg["experiments"]["primary"] = {"policy": "token-vla", "site": "x", "ranking": "task_mean"}
    with pytest.raises(ValidationError, match="two different rankings"):
        StudyConfig(**cfg)
    # replicates: other policies of the study with the declared site
    cfg["experiments"]["primary"] = {"policy": "token-vla", "site": TOKEN_SITES[0], "replicates": ["flow-vla"]}
    with pytest.raises(ValidationError, match="replicates"):
        StudyConfig(**cfg)
    cfg["policies"].append({**cfg["policies"][0], "label": "token-vla-s1"})
    cfg["experiments"]["primary"]["replicates"] = ["token-vla-s1"]
    on = StudyConfig(**cfg)
    assert [enabled_experiments(on, p).count("primary_contrast") for p in on.policies] == [1, 0, 1]


def test_config_file_merges_over_the_profile_and_bad_fields_are_named(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("record:\n  episodes_per_task: 3\nsae:\n  steps: 20\n")
    cfg = load_config("quick", f)
    assert cfg.record.episodes_per_task == 3 and cfg.sae["steps"] == 20
    assert cfg.record.batch_size == profile_config("quick").record.batch_size  # untouched fields stay
    f.write_text("sae:\n  stepz: 20\n")
    with pytest.raises(ValueError, match="stepz"):
        load_config("quick", f)
    f.write_text("events:\n  clustering:\n    distance_threshold: -1\n")
    with pytest.raises(ValueError, match="distance_threshold"):
        load_config("quick", f)
    with pytest.raises(ValueError, match="hook_sites"):
        PolicyPlan(policy="token-vla", sites=["backbone.blocks.0.hook_resid_post"], k=2,
                   hook_sites=["backbone.blocks.1.hook_mlp_out", "backbone.blocks.0.hook_resid_post"])
    with pytest.raises(ValueError, match="labels repeat"):
        StudyConfig(policies=[PolicyPlan(policy="token-vla", sites=["a"], k=1), PolicyPlan(policy="token-vla", sites=["b"], k=1)])


def test_a_run_directory_refuses_another_config(tmp_path):
    from eventsae.study import prepare_run

    cfg = profile_config("quick")
    prepare_run(tmp_path, cfg)
    prepare_run(tmp_path, cfg.model_copy(update={"threads": 1}))  # threads do not change results
    other = cfg.model_copy(update={"record": RecordSettings(episodes_per_task=1)})
    prepare_run(tmp_path, other)  # nothing was written yet: the corrected config replaces the first
    (tmp_path / "token-vla" / "rollouts").mkdir(parents=True)  # a stage wrote into the run: the config is pinned
    with pytest.raises(RunDirError, match="record.episodes_per_task"):
        prepare_run(tmp_path, cfg)
    with pytest.raises(ValueError, match="unknown stage"):
        run_demo(tmp_path, cfg, stages=["recrod"])


def test_timings_keep_the_time_a_stage_took_when_it_ran(tmp_path):
    from eventsae.study import Timings

    t = Timings(tmp_path)
    t.record("token-vla", "record", 12.5, "ran", "36 episodes")
    t.record("token-vla", "sae", 3.0, "failed")
    t = Timings(tmp_path)  # reloaded from timings.json
    t.record("token-vla", "record", 0.0, "skipped", "36 episodes")
    t.record("token-vla", "sae", 7.25, "ran")
    data = rundir.read_json(tmp_path / "demo" / "timings.json")
    assert [(e["stage"], e["status"], e["seconds"]) for e in data["stages"]] == [("record", "skipped", 12.5), ("sae", "ran", 7.25)]
    assert data["seconds_ran_total"] == 7.25


def test_print_config_round_trips(tmp_path):
    from typer.testing import CliRunner

    from eventsae.cli import _register_all, app

    _register_all()
    res = CliRunner().invoke(app, ["demo", "--profile", "paper", "--print-config"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.output)
    (tmp_path / "c.json").write_text(json.dumps(data))
    assert load_config("quick", tmp_path / "c.json") == profile_config("paper")


# ---------------------------------------------------------------------------------------
# The whole pipeline on tiny random policies (real stages, real Meta-World)


def tiny_config(ckpts: dict[str, Path]) -> StudyConfig:
    return StudyConfig(
        profile="test", suite="default", tasks=TASKS,
        policies=[PolicyPlan(policy=str(ckpts["token"]), label="tiny-token", k=2, token_kind="predicts_action",
                             sites=["backbone.blocks.1.hook_resid_post", "backbone.blocks.0.hook_resid_post"]),
                  PolicyPlan(policy=str(ckpts["flow"]), label="tiny-flow", k=2,
                             sites=["expert.blocks.1.hook_resid_post", "backbone.blocks.0.hook_resid_post"])],
        record=RecordSettings(episodes_per_task=4, batch_size=4, max_steps=30),
        sae={"steps": 200, "batch_size": 256, "max_eval_rows": 5000, "norm_sample_rows": 2048},
        keyframes={"eta": 0.005},
        events={"encoder": {"name": "pixels"}, "clip_radius": 2, "image_scale": 1,
                "clustering": {"distance_threshold": 0.6, "coverage_threshold": 0.25}},
        experiments=ExperimentSettings(episodes_per_task=2, batch_size=2, max_steps=15, alphas=[0.0, 0.5, 1.0],
                                       alpha_rankings=["event_aligned", "random_alive"], target_offtarget_clusters_per_task=1,
                                       joint_dropout_features=4, joint_dropout_seeds=[0], probe_folds=2, gallery_features=1,
                                       gallery_frames=3,
                                       primary=PrimaryContrast(policy="tiny-token", site="backbone.blocks.1.hook_resid_post")),
    )


@pytest.fixture(scope="module")
def tiny_ckpts(tmp_path_factory):
    pol = _load("policies_conftest", Path(__file__).parent / "policies" / "conftest.py")
    root = tmp_path_factory.mktemp("tiny_ckpts")
    out = {}
    for kind in ("token", "flow"):
        out[kind] = root / f"tiny-{kind}"
        pol.tiny_policy(kind, seed=1).save(out[kind])
    return out


def test_tiny_demo_end_to_end_resumes_and_reports(tmp_path, tiny_ckpts):
    cfg = tiny_config(tiny_ckpts)
    run = tmp_path / "run"
    out = run_demo(run, cfg, stages=["record", "sae"])
    assert out["report"] is None
    assert all(stage_done(run, cfg, p, s) for p in cfg.policies for s in ("record", "sae"))
    assert not any(stage_done(run, cfg, p, "keyframes") for p in cfg.policies)
    out = run_demo(run, cfg)  # the rest; record and sae are skipped
    t = {(e["policy"], e["stage"]): e for e in out["timings"]}
    assert t[("tiny-token", "record")]["status"] == "skipped" and t[("tiny-token", "record")]["seconds"] > 0
    assert t[("tiny-flow", "experiments")]["status"] == "ran"
    for p in cfg.policies:
        sub = run / p.name
        for stage in STAGES[:-1]:
            assert stage_done(run, cfg, p, stage), (p.name, stage)
        assert (sub / "experiments" / "trials.sqlite").exists()
        for name in ("fidelity", "zero_out", "alpha_sweep", "joint_dropout", "steering"):
            assert list((sub / "experiments" / name).glob("*.csv")), name
    # the intervention site is chosen by Hooked SR; the flow policy's other stream gets its own zero-out
    for p in cfg.policies:
        choice = rundir.read_json(run / p.name / "experiments" / "site_choice.json")
        assert choice["site"] in p.sites and set(choice["per_stream"]) == {s.split(".")[0] for s in p.sites}
        assert rundir.read_json(run / p.name / "experiments" / "zero_out" / "plan.json")["meta"]["site"] == choice["site"]
    flow_choice = rundir.read_json(run / "tiny-flow" / "experiments" / "site_choice.json")
    other = [st for st in flow_choice["per_stream"] if flow_choice["per_stream"][st] != flow_choice["site"]]
    assert len(other) == 1 and (run / "tiny-flow" / "experiments" / f"zero_out__{other[0]}" / "zero_out_summary.csv").exists()
    assert not list((run / "tiny-token" / "experiments").glob("zero_out__*"))  # one stream: nothing more
    zo = pd.read_csv(run / "report" / "tables" / "zero_out.csv")
    assert set(zo[zo["policy"] == "tiny-flow"]["site"]) == set(flow_choice["per_stream"].values())
    assert {"forward_reach", "action_change", "p_vs_baseline", "detectable_drop"} <= set(zo.columns)
    # every p-value of a policy is Holm-adjusted within its family (never below the raw p); the pre-registered
    # contrast runs on the token policy only, on the zero-out's own trials, and heads the report
    for col in ("p_vs_baseline", "p_vs_random_seeds"):
        both = zo[[col, f"{col}_holm"]].dropna()
        assert len(both) and (both[f"{col}_holm"] >= both[col] - 1e-12).all(), col
    ev = pd.read_csv(run / "report" / "tables" / "event_stats.csv")  # the edge-artefact counts reach the report
    assert (ev["terminal_events"] == 0).all() and (ev["paper_keyframes_per_rollout"] == "3.9-6.9").all()
    assert (ev["endpoints_excluded"] > 0).all()
    stab = pd.read_csv(run / "report" / "tables" / "ranking_stability.csv")  # every ranked site's split-half agreement
    assert set(stab["ranking"]) == {"event_aligned", "window_mean", "task_mean", "attribution"}
    assert stab["agreement"].between(0, 1).all()  # the rank stage ran the attribution at every site: a real row each
    # the attribution ranking (rank stage) is zeroed with the others, and screened against the closed-loop ΔSR
    screen = pd.read_csv(run / "report" / "tables" / "zero_out_attribution.csv")
    assert set(screen["measure"]) == {"kl", "chunk_l2"} and (screen["attribution_s"] > 0).all()
    assert "attribution" in set(zo["ranking"])
    assert set(zip(stab["policy"], stab["site"])) == {(p.name, s) for p in cfg.policies for s in p.sites}
    prim = pd.read_csv(run / "tiny-token" / "experiments" / "primary_contrast" / "primary_contrast.csv")
    assert len(prim) == 1 and prim.iloc[0]["site"] == "backbone.blocks.1.hook_resid_post"
    assert prim.iloc[0]["verdict"] in ("supported", "contradicted", "not detected", "no reach", "same features")
    assert not (run / "tiny-flow" / "experiments" / "primary_contrast").exists()
    html = (run / "report" / "index.html").read_text()
    assert "Primary contrast (pre-registered)" in html and "p vs baseline (Holm)" in html
    assert html.index("Primary contrast (pre-registered)") < html.index('<section id="zero-out"')
    timings = rundir.read_json(run / "demo" / "timings.json")
    assert {e["stage"] for e in timings["stages"]} == set(STAGES) - {"train"}  # no policy here is trained in the run
    manifest = json.loads((run / "report" / "manifest.json").read_text())
    status = {s["id"]: s for s in manifest["sections"]}
    for sec in ("summary", "fidelity", "events", "heatmaps", "overlap", "zero-out", "topk", "alpha", "joint-dropout",
                "steering", "timings"):
        assert status[sec]["status"] == "ok", (sec, status[sec])
    # random tiny policies rarely succeed: a probe without both outcomes is recorded as not run, with the reason
    for p in cfg.policies:
        skipped = run / p.name / "experiments" / "probes" / "SKIPPED.json"
        assert skipped.exists() or list((run / p.name / "experiments" / "probes").glob("*.csv"))
    # a second run skips everything and rebuilds the same report
    again = run_demo(run, cfg)
    assert all(e["status"] == "skipped" for e in again["timings"] if e["stage"] != "report")
    browser = _load("report_browser", Path(__file__).parent / "report" / "browser.py")
    if browser.chromium_or_skip_reason() is None:
        got = browser.inspect_report(run / "report" / "index.html")
        assert not [m for m in got["console"] if m["type"] == "error"] and not got["page_errors"]
        assert len(got["figures"]) == len(manifest["figures"]) and all(f["w"] > 0 for f in got["figures"])


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("EVENTSAE_QUICK_DEMO_TEST"), reason="set EVENTSAE_QUICK_DEMO_TEST=1: the quick "
                    "profile with the built-in policies takes ~20 minutes on 2 cores")
def test_quick_profile_end_to_end(tmp_path):
    from typer.testing import CliRunner

    from eventsae.cli import _register_all, app

    _register_all()
    res = CliRunner().invoke(app, ["demo", "--run", str(tmp_path / "demo")])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "demo" / "report" / "index.html").exists()
    manifest = json.loads((tmp_path / "demo" / "report" / "manifest.json").read_text())
    assert {"sae_fidelity", "zero_out", "topk", "alpha_sweep", "steering", "primary_contrast",
            "ranking_stability"} <= {t["id"] for t in manifest["tables"]}
    import pandas as pd

    from eventsae.experiments.defs.primary_contrast import VERDICTS

    run, tables = tmp_path / "demo", tmp_path / "demo" / "report" / "tables"
    assert "delta-vs-size" in {f["id"] for f in manifest["figures"]}
    # the pre-registered contrast ran at the declared site (it passed the Hooked SR gate), on the zero-out's trials
    prim = pd.read_csv(tables / "primary_contrast.csv")
    assert len(prim) == 1 and prim.iloc[0]["site"] == "backbone.blocks.3.hook_resid_post", prim.to_string()
    r = prim.iloc[0]
    zo = pd.read_csv(run / "token-vla" / "experiments" / "zero_out" / "zero_out_summary.csv").set_index("ranking")
    assert r["verdict"] in VERDICTS
    assert r["delta_contrast"] == pytest.approx(zo.loc["event_aligned", "sr"] - zo.loc["task_mean", "sr"])
    # a null says what the test could have seen (2026-12-22: -6.7 pp, p 0.122, detectable 24.3 pp)
    assert r["verdict"] != "not detected" or 0 < r["detectable_difference"] < 1
    # every exploratory p-value is Holm-adjusted within its policy's family, never below the raw value
    rep = pd.read_csv(tables / "zero_out.csv")
    for col in [c for c in rep.columns if c.startswith("p_") and not c.endswith("_holm")]:
        both = rep[[col, f"{col}_holm"]].dropna()
        assert (both[f"{col}_holm"] >= both[col] - 1e-12).all(), col
    # the controls edit as much as they claim: a random direction at the ranking's own size (closed loop, so within
    # 10% where the edit leaves behaviour unchanged), matched-random features that fire where random-alive's do not
    for ranking in ("event_aligned", "task_mean"):
        ratio = zo.loc[f"random_direction:{ranking}", "rel_update"] / zo.loc[ranking, "rel_update"]
        assert 0.9 < ratio < 1.1, (ranking, ratio)
        assert zo.loc[f"matched_random:{ranking}", "forward_reach"] > 10 * zo.loc["random_alive", "forward_reach"] + 0.01
    jd = pd.read_csv(run / "token-vla" / "experiments" / "joint_dropout" / "joint_dropout.csv")
    dose = jd[jd["n_features"] != 16].set_index("intervention")
    assert set(dose.index) == {"dropout", "random_direction"}, jd.to_string()
    assert abs(float(dose.loc["dropout", "fraction_of_alive"]) - 0.25) < 0.01
    assert 0.9 < dose.loc["random_direction", "rel_update"] / dose.loc["dropout", "rel_update"] < 1.1
    shutil.rmtree(tmp_path / "demo")


def test_profiles_matched_controls():
    """Every informed ranking gets its matched controls by default; the quick demo keeps two of them."""
    from eventsae.experiments.defs.zero_out import ZeroOutConfig

    assert profile_config("quick").experiments.matched_controls == ["event_aligned", "task_mean"]
    for name in ("standard", "paper"):
        assert profile_config(name).experiments.matched_controls == ["event_aligned", "window_mean", "task_mean",
                                                                       "attribution"]
    assert ZeroOutConfig(site="s").matched_controls == ExperimentSettings().matched_controls
    with pytest.raises(ValueError, match="not informed rankings"):
        ExperimentSettings(matched_controls=["random_alive"])


def test_profiles_joint_dropout_sites_and_dose():
    """quick: the 16-feature probe and the dose at the intervention site only; standard: the probe at every site,
    the dose at the intervention site; paper: the probe at every site, no dose."""
    from eventsae.experiments.defs.joint_dropout import study_config

    sites, main = ["backbone.blocks.3.hook_resid_post", "backbone.blocks.0.hook_resid_post"], "backbone.blocks.0.hook_resid_post"
    q = study_config(profile_config("quick").experiments, sites, main, "predicts_action")
    s = study_config(profile_config("standard").experiments, sites, main, "predicts_action")
    p = study_config(profile_config("paper").experiments, sites, main, None)
    assert (q.sites, q.dose_site, q.dose_fractions, q.n_features) == ([main], main, [0.25], 16)
    assert (s.sites, s.dose_site, s.dose_fractions, s.seeds) == (sites, main, [0.25], [0, 1])
    assert (p.sites, p.dose_fractions, p.seeds) == (sites, [], [0, 1, 2])


def test_intervention_site_is_the_first_listed_that_passes_the_hooked_sr_gate():
    import pandas as pd

    from eventsae.experiments.study_runner import choose_site
    from eventsae.stats import wilson_interval

    sites = ["backbone.blocks.3.hook_resid_post", "backbone.blocks.0.hook_resid_post", "expert.blocks.1.hook_resid_post"]

    def table(raw: int, hooked: list[int], n: int = 30):
        r = wilson_interval(raw, n)
        hs = [wilson_interval(h, n) for h in hooked]
        return pd.DataFrame({"site": sites, "raw_sr": r.estimate, "raw_sr_lo": r.low, "raw_sr_hi": r.high,
                             "hooked_sr": [h.estimate for h in hs], "hooked_sr_lo": [h.low for h in hs],
                             "hooked_sr_hi": [h.high for h in hs], "fve": [0.9, 0.99, 0.95]})

    # a one-trial difference in Hooked SR (20/30 against 22/30) no longer decides: the first listed site stays
    c = choose_site(table(22, [20, 22, 21]), sites)
    assert c["site"] == sites[0] and c["secondary"] == sites[1:] and not c["refused"] and "gate" in c["rule"]
    assert [x["site"] for x in c["candidates"]] == sites
    # a site whose reconstruction measurably breaks the policy is refused, with its reason, and the next one is used
    c = choose_site(table(24, [6, 23, 24]), sites)
    assert c["site"] == sites[1] and list(c["refused"]) == [sites[0]] and "below the raw SR" in c["refused"][sites[0]]
    # a drop the trials cannot tell from noise is not refused (the intervals overlap)
    assert choose_site(table(24, [17, 23, 24]), sites)["site"] == sites[0]
    # every site refused: no intervention site, and the experiments that need one say why
    c = choose_site(table(28, [2, 3, 4]), sites)
    assert c["site"] is None and set(c["refused"]) == set(sites)




# ---------------------------------------------------------------------------------------
# A policy trained in the run (another training seed of a recipe): the train stage


def _tiny_recipe(path: Path) -> Path:
    path.write_text(json.dumps({
        "policy": {"kind": "token", "name": "tiny-recipe", "suite": "default", "d_model": 32, "n_layers": 2, "n_heads": 2,
                   "n_kv_heads": 2, "head_dim": 16, "d_ff": 64, "state_inputs": ["proprio", "goal_pos"]},
        "demos_per_task": 1, "steps": 4, "batch_size": 8, "warmup": 1, "eval_episodes": 0}))
    return path


def test_train_stage_trains_the_seed_and_later_stages_use_it(tmp_path):
    from eventsae.pipeline import trained_policy_problem
    from eventsae.policies.base import load_policy

    recipe = _tiny_recipe(tmp_path / "recipe.json")
    plan = PolicyPlan(policy=str(recipe), label="tiny-seed3", train_seed=3, train={"steps": 3}, k=1,
                      sites=["backbone.blocks.1.hook_resid_post"])
    cfg = StudyConfig(profile="test", suite="default", tasks=["reach-v3"], policies=[plan],
                      record=RecordSettings(episodes_per_task=2, batch_size=2, max_steps=10))
    run = tmp_path / "run"
    assert not stage_done(run, cfg, plan, "train")
    out = run_demo(run, cfg, stages=["train", "record"])
    ckpt = run / "tiny-seed3" / "policy"
    stored = json.loads((ckpt / "config.json").read_text())["train"]
    assert (stored["seed"], stored["steps"], stored["policy"]["name"]) == (3, 3, "tiny-seed3")  # seed and overrides
    assert load_policy(ckpt).config.name == "tiny-seed3"
    rec = rundir.read_json(run / "tiny-seed3" / "rollouts" / "config.json")["config"]
    assert Path(rec["policy"]) == ckpt  # record ran the checkpoint the run trained, not the recipe's name
    assert [e["stage"] for e in out["timings"]] == ["train", "record"]
    assert stage_done(run, cfg, plan, "train") and stage_done(run, cfg, plan, "record")
    again = run_demo(run, cfg, stages=["train", "record"])
    assert all(e["status"] == "skipped" for e in again["timings"])
    # another seed is another checkpoint: the stored one is not taken for it
    other = plan.model_copy(update={"train_seed": 4})
    assert "keys differ: seed" in trained_policy_problem(ckpt, other.train_config(threads=2))
    # a damaged checkpoint is not done; with later stages run on it, training it again is refused, naming the folder
    (ckpt / "model.safetensors").write_bytes(b"\0" * 16)
    assert not stage_done(run, cfg, plan, "train")
    with pytest.raises(RunDirError, match="stages after train already used it"):
        run_demo(run, cfg, stages=["train"])


def test_train_seed_needs_a_recipe(tmp_path):
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="train_seed needs a train recipe"):
        PolicyPlan(policy=str(tmp_path / "nowhere"), train_seed=1, k=1, sites=["backbone.blocks.1.hook_resid_post"])
    with pytest.raises(ValidationError, match="need a train_seed"):
        PolicyPlan(policy="token-vla", train={"steps": 5}, k=1, sites=["backbone.blocks.1.hook_resid_post"])
    with pytest.raises(ValidationError, match="steps"):
        PolicyPlan(policy="token-vla", train_seed=1, train={"steps": -5}, k=1, sites=["backbone.blocks.1.hook_resid_post"])


def test_replicate_profile_trains_two_more_seeds_of_the_primary_policy():
    cfg = profile_config("replicate")
    prim = cfg.experiments.primary
    assert prim is not None and prim.policy == "token-vla" and prim.replicates == ["token-vla-seed1", "token-vla-seed2"]
    seeds = {p.name: p.train_seed for p in cfg.policies}
    assert seeds == {"token-vla": None, "token-vla-seed1": 1, "token-vla-seed2": 2}  # the shipped checkpoint is seed 0
    shipped = json.loads((Path(__file__).parents[1] / "src/eventsae/assets/policies/token-vla/config.json").read_text())["train"]
    for plan in cfg.policies[1:]:
        tc = plan.train_config(threads=2).model_dump(mode="json")
        # the same recipe as the shipped checkpoint but for the seed and the name (and the held-out evaluation after
        # training, which does not touch the weights)
        skip = ("seed", "policy", "eval_episodes")
        diff = rundir.diff_keys({k: v for k, v in shipped.items() if k not in skip},
                                {k: v for k, v in tc.items() if k not in skip})
        assert diff == [], diff
        assert {**tc["policy"], "name": "token-vla"} == shipped["policy"]
    assert cfg.experiments.zero_out and cfg.experiments.fidelity and not cfg.experiments.alphas


def test_study_experiments_build_their_envs_with_the_policys_protocol(tmp_path, monkeypatch):
    """A real VLA's evaluation protocol (read from its checkpoint's files) reaches the study's env factory, as it
    reaches record's: a LIBERO study on a 7-d OpenVLA would otherwise be refused (or run without its crop)."""
    import eventsae.envs.worlds as worlds
    from eventsae.experiments.study_runner import StudyExperiments

    site = "backbone.blocks.1.hook_resid_post"
    plan = PolicyPlan(policy="openvla:/ckpt/openvla-7b-libero", label="ovla", k=1, sites=[site])
    cfg = StudyConfig(profile="test", suite="default", tasks=TASKS, policies=[plan])
    sub = tmp_path / "run" / "ovla"
    rundir.prepare_stage(sub / "rollouts", {"world": "libero", "image_size": 64, "policy": plan.policy})
    (sub / "sae" / site).mkdir(parents=True)
    (sub / "sae" / site / "cfg.json").write_text("{}")
    seen = {}
    monkeypatch.setattr(worlds, "spec_protocol", lambda spec, world: ("protocol of", spec, world))
    monkeypatch.setattr(worlds, "world_env_factory", lambda world, **kw: seen.setdefault("factory", (world, kw)))
    ex = StudyExperiments(tmp_path / "run", cfg, plan)
    ex.executor.close()
    world, kw = seen["factory"]
    assert world == "libero" and kw["protocol"] == ("protocol of", plan.policy, "libero")


def test_a_plan_can_run_some_of_the_experiments_only():
    from pydantic import ValidationError

    from eventsae.experiments.study_runner import enabled_experiments

    cfg = profile_config("standard")
    planted = next(p for p in cfg.policies if p.name == "flow-vla-planted")
    token = next(p for p in cfg.policies if p.name == "token-vla")
    assert enabled_experiments(cfg, planted) == ["fidelity", "calibration"]
    # the construction that passed on three SAE seeds at these sizes: the plant on while the gripper closes or opens
    from eventsae.policies.planted import parse_target

    base, plant = parse_target(planted.policy.removeprefix("planted:"))
    assert (base, plant.window, plant.closing_low, plant.closing_high) == ("flow-vla", "closing", 0.7, 0.97)
    assert (plant.amplitude, plant.decoy_amplitude, plant.phase) == (0.6, 1.0, "window")
    assert {"fidelity", "zero_out", "alpha_sweep", "joint_dropout"} <= set(enabled_experiments(cfg, token))
    with pytest.raises(ValidationError, match="unknown experiments"):
        PolicyPlan(policy="token-vla", sites=["a"], k=1, experiments=["zero_out", "telepathy"])


def test_profiles_run_on_the_phase_suite():
    for name in PROFILES:
        assert profile_config(name).suite == "phase", name
    assert StudyConfig(policies=[PolicyPlan(policy="token-vla", sites=["a"], k=1)]).suite == "phase"

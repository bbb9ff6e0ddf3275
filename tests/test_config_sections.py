"""The study config's experiments section: the shared trial settings, then one section per registered experiment
(validated by the model its spec declares), with the flat keys of earlier configs still read."""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from eventsae.config import EXPERIMENTS, FLAT_KEYS, ExperimentSettings, StudyConfig
from eventsae.experiments.registry import (
    ExperimentError,
    ExperimentSkipped,
    ExperimentSpec,
    get_experiment,
    register_experiment,
    study_default,
    unregister_experiment,
)
from eventsae.experiments.study_runner import enabled_experiments
from eventsae.rundir import RunDirError
from eventsae.study import PROFILES, load_config, prepare_run, profile_config

# The resolved Config of each enabled experiment of each profile's policy under HEAD 6b44b10 (before the sections),
# in running order, the intervention site being the policy's first site; "skipped": the calibration on a policy
# that is not planted. The phase-gated zero-out came after (NEW_SECTIONS): its rows are its own.
OLD_CONFIGS = {
    ("quick", "flow-vla", "fidelity"):
        {"offline_rows": 200000, "seed": 0, "sites": ["expert.blocks.3.hook_resid_post",
         "backbone.blocks.1.hook_resid_post"], "token_kind": None},
    ("quick", "flow-vla", "zero_out"):
        {"control_seed": 0, "k": 2, "matched_controls": ["event_aligned", "task_mean"], "rankings": ["event_aligned",
         "window_mean", "task_mean", "random_alive", "attribution"], "seed": 0, "site":
         "expert.blocks.3.hook_resid_post", "token_kind": None},
    ("quick", "flow-vla", "calibration"):
        "skipped",
    # since 2026-12-25 no matched controls at the other stream (its zero_out_streams section), as in standard; under
    # 6b44b10 they were the zero-out's ["event_aligned", "task_mean"]
    ("quick", "flow-vla", "zero_out_streams"):
        {"k": 2, "matched_controls": [], "seed": 0, "token_kind": None},
    ("quick", "flow-vla", "alpha_sweep"):
        {"alphas": [0.0, 0.5, 1.0], "k": 2, "rankings": ["event_aligned"], "seed": 0, "site":
         "expert.blocks.3.hook_resid_post", "token_kind": None},
    ("quick", "flow-vla", "target_offtarget"):
        {"clusters_per_task": 1, "seed": 0, "site": "expert.blocks.3.hook_resid_post", "token_kind": None},
    ("quick", "flow-vla", "joint_dropout"):
        {"dose_controls": True, "dose_fractions": [0.25], "dose_site": "expert.blocks.3.hook_resid_post",
         "n_features": 16, "seed": 0, "seeds": [0], "sites": ["expert.blocks.3.hook_resid_post"], "token_kind": None},
    ("quick", "flow-vla", "steering"):
        {"alpha": None, "feature": None, "random_seeds": [0], "rho": 1.54, "seed": 0, "site":
         "expert.blocks.3.hook_resid_post", "token_kind": None},
    ("quick", "flow-vla", "probes"):
        {"C": 1.0, "aggregation": "kind_mean:action", "folds": 3, "seed": 0, "sites":
         ["expert.blocks.3.hook_resid_post", "backbone.blocks.1.hook_resid_post"]},
    ("quick", "flow-vla", "gallery"):
        {"n_features": 1, "n_frames": 6},
    ("quick", "token-vla", "fidelity"):
        {"offline_rows": 200000, "seed": 0, "sites": ["backbone.blocks.3.hook_resid_post",
         "backbone.blocks.0.hook_resid_post"], "token_kind": "predicts_action"},
    ("quick", "token-vla", "zero_out"):
        {"control_seed": 0, "k": 2, "matched_controls": ["event_aligned", "task_mean"], "rankings": ["event_aligned",
         "window_mean", "task_mean", "random_alive", "attribution"], "seed": 0, "site":
         "backbone.blocks.3.hook_resid_post", "token_kind": "predicts_action"},
    ("quick", "token-vla", "primary_contrast"):
        {"against": "task_mean", "alpha": 0.05, "k": 2, "ranking": "event_aligned", "seed": 0, "site":
         "backbone.blocks.3.hook_resid_post", "token_kind": "predicts_action"},
    ("quick", "token-vla", "calibration"):
        "skipped",
    ("quick", "token-vla", "alpha_sweep"):
        {"alphas": [0.0, 0.5, 1.0], "k": 2, "rankings": ["event_aligned"], "seed": 0, "site":
         "backbone.blocks.3.hook_resid_post", "token_kind": "predicts_action"},
    ("quick", "token-vla", "target_offtarget"):
        {"clusters_per_task": 1, "seed": 0, "site": "backbone.blocks.3.hook_resid_post", "token_kind":
         "predicts_action"},
    ("quick", "token-vla", "joint_dropout"):
        {"dose_controls": True, "dose_fractions": [0.25], "dose_site": "backbone.blocks.3.hook_resid_post",
         "n_features": 16, "seed": 0, "seeds": [0], "sites": ["backbone.blocks.3.hook_resid_post"], "token_kind":
         "predicts_action"},
    ("quick", "token-vla", "steering"):
        {"alpha": None, "feature": None, "random_seeds": [0], "rho": 1.54, "seed": 0, "site":
         "backbone.blocks.3.hook_resid_post", "token_kind": "predicts_action"},
    ("quick", "token-vla", "probes"):
        {"C": 1.0, "aggregation": "kind_mean:action", "folds": 3, "seed": 0, "sites":
         ["backbone.blocks.3.hook_resid_post", "backbone.blocks.0.hook_resid_post"]},
    ("quick", "token-vla", "gallery"):
        {"n_features": 1, "n_frames": 6},
    ("standard", "flow-vla", "fidelity"):
        {"offline_rows": 200000, "seed": 0, "sites": ["expert.blocks.3.hook_resid_post",
         "backbone.blocks.1.hook_resid_post"], "token_kind": None},
    ("standard", "flow-vla", "zero_out"):
        {"control_seed": 0, "k": 3, "matched_controls": ["event_aligned", "window_mean", "task_mean", "attribution"],
         "rankings": ["event_aligned", "window_mean", "task_mean", "random_alive", "attribution"], "seed": 0, "site":
         "expert.blocks.3.hook_resid_post", "token_kind": None},
    ("standard", "flow-vla", "calibration"):
        "skipped",
    # since 2026-12-25 the standard profile sets no matched controls at the other stream (its zero_out_streams
    # section); under 6b44b10 they were the zero-out's: ["event_aligned", "window_mean", "task_mean", "attribution"]
    ("standard", "flow-vla", "zero_out_streams"):
        {"k": 3, "matched_controls": [], "seed": 0, "token_kind": None},
    ("standard", "flow-vla", "alpha_sweep"):
        {"alphas": [0.0, 0.5, 1.0], "k": 3, "rankings": ["event_aligned", "random_alive"], "seed": 0, "site":
         "expert.blocks.3.hook_resid_post", "token_kind": None},
    ("standard", "flow-vla", "phase_gated"):
        {"k": 3, "phases": 1, "seed": 0, "site": "expert.blocks.3.hook_resid_post", "token_kind": None},
    ("standard", "flow-vla", "joint_dropout"):
        {"dose_controls": True, "dose_fractions": [0.25], "dose_site": "expert.blocks.3.hook_resid_post",
         "n_features": 16, "seed": 0, "seeds": [0, 1], "sites": ["expert.blocks.3.hook_resid_post",
         "backbone.blocks.1.hook_resid_post"], "token_kind": None},
    ("standard", "flow-vla", "probes"):
        {"C": 1.0, "aggregation": "kind_mean:action", "folds": 3, "seed": 0, "sites":
         ["expert.blocks.3.hook_resid_post", "backbone.blocks.1.hook_resid_post"]},
    ("standard", "flow-vla-planted", "fidelity"):
        {"offline_rows": 200000, "seed": 0, "sites": ["expert.blocks.3.hook_resid_post"], "token_kind": None},
    ("standard", "flow-vla-planted", "calibration"):
        {"k": 3, "member_cos": 0.4, "min_cos": 0.5, "seed": 0, "site": "expert.blocks.3.hook_resid_post",
         "token_kind": None},
    ("standard", "token-vla", "fidelity"):
        {"offline_rows": 200000, "seed": 0, "sites": ["backbone.blocks.3.hook_resid_post",
         "backbone.blocks.0.hook_resid_post"], "token_kind": "predicts_action"},
    ("standard", "token-vla", "zero_out"):
        {"control_seed": 0, "k": 3, "matched_controls": ["event_aligned", "window_mean", "task_mean", "attribution"],
         "rankings": ["event_aligned", "window_mean", "task_mean", "random_alive", "attribution"], "seed": 0, "site":
         "backbone.blocks.3.hook_resid_post", "token_kind": "predicts_action"},
    ("standard", "token-vla", "primary_contrast"):
        {"against": "task_mean", "alpha": 0.05, "k": 3, "ranking": "event_aligned", "seed": 0, "site":
         "backbone.blocks.3.hook_resid_post", "token_kind": "predicts_action"},
    ("standard", "token-vla", "calibration"):
        "skipped",
    ("standard", "token-vla", "alpha_sweep"):
        {"alphas": [0.0, 0.5, 1.0], "k": 3, "rankings": ["event_aligned", "random_alive"], "seed": 0, "site":
         "backbone.blocks.3.hook_resid_post", "token_kind": "predicts_action"},
    ("standard", "token-vla", "phase_gated"):
        {"k": 3, "phases": 1, "seed": 0, "site": "backbone.blocks.3.hook_resid_post", "token_kind": "predicts_action"},
    ("standard", "token-vla", "joint_dropout"):
        {"dose_controls": True, "dose_fractions": [0.25], "dose_site": "backbone.blocks.3.hook_resid_post",
         "n_features": 16, "seed": 0, "seeds": [0, 1], "sites": ["backbone.blocks.3.hook_resid_post",
         "backbone.blocks.0.hook_resid_post"], "token_kind": "predicts_action"},
    ("standard", "token-vla", "probes"):
        {"C": 1.0, "aggregation": "kind_mean:action", "folds": 3, "seed": 0, "sites":
         ["backbone.blocks.3.hook_resid_post", "backbone.blocks.0.hook_resid_post"]},
    ("replicate", "token-vla", "fidelity"):
        {"offline_rows": 200000, "seed": 0, "sites": ["backbone.blocks.3.hook_resid_post",
         "backbone.blocks.0.hook_resid_post"], "token_kind": "predicts_action"},
    ("replicate", "token-vla", "zero_out"):
        {"control_seed": 0, "k": 3, "matched_controls": ["event_aligned", "task_mean"], "rankings": ["event_aligned",
         "window_mean", "task_mean", "random_alive", "attribution"], "seed": 0, "site":
         "backbone.blocks.3.hook_resid_post", "token_kind": "predicts_action"},
    ("replicate", "token-vla", "primary_contrast"):
        {"against": "task_mean", "alpha": 0.05, "k": 3, "ranking": "event_aligned", "seed": 0, "site":
         "backbone.blocks.3.hook_resid_post", "token_kind": "predicts_action"},
    ("replicate", "token-vla", "calibration"):
        "skipped",
    ("replicate", "token-vla-seed1", "fidelity"):
        {"offline_rows": 200000, "seed": 0, "sites": ["backbone.blocks.3.hook_resid_post",
         "backbone.blocks.0.hook_resid_post"], "token_kind": "predicts_action"},
    ("replicate", "token-vla-seed1", "zero_out"):
        {"control_seed": 0, "k": 3, "matched_controls": ["event_aligned", "task_mean"], "rankings": ["event_aligned",
         "window_mean", "task_mean", "random_alive", "attribution"], "seed": 0, "site":
         "backbone.blocks.3.hook_resid_post", "token_kind": "predicts_action"},
    ("replicate", "token-vla-seed1", "primary_contrast"):
        {"against": "task_mean", "alpha": 0.05, "k": 3, "ranking": "event_aligned", "seed": 0, "site":
         "backbone.blocks.3.hook_resid_post", "token_kind": "predicts_action"},
    ("replicate", "token-vla-seed1", "calibration"):
        "skipped",
    ("replicate", "token-vla-seed2", "fidelity"):
        {"offline_rows": 200000, "seed": 0, "sites": ["backbone.blocks.3.hook_resid_post",
         "backbone.blocks.0.hook_resid_post"], "token_kind": "predicts_action"},
    ("replicate", "token-vla-seed2", "zero_out"):
        {"control_seed": 0, "k": 3, "matched_controls": ["event_aligned", "task_mean"], "rankings": ["event_aligned",
         "window_mean", "task_mean", "random_alive", "attribution"], "seed": 0, "site":
         "backbone.blocks.3.hook_resid_post", "token_kind": "predicts_action"},
    ("replicate", "token-vla-seed2", "primary_contrast"):
        {"against": "task_mean", "alpha": 0.05, "k": 3, "ranking": "event_aligned", "seed": 0, "site":
         "backbone.blocks.3.hook_resid_post", "token_kind": "predicts_action"},
    ("replicate", "token-vla-seed2", "calibration"):
        "skipped",
    ("control", "flow-vla-planted", "fidelity"):
        {"offline_rows": 200000, "seed": 0, "sites": ["expert.blocks.3.hook_resid_post"], "token_kind": None},
    ("control", "flow-vla-planted", "zero_out"):
        {"control_seed": 0, "k": 3, "matched_controls": [], "rankings": ["event_aligned", "window_mean", "task_mean",
         "random_alive", "attribution"], "seed": 0, "site": "expert.blocks.3.hook_resid_post", "token_kind": None},
    ("control", "flow-vla-planted", "calibration"):
        {"k": 3, "member_cos": 0.4, "min_cos": 0.5, "seed": 0, "site": "expert.blocks.3.hook_resid_post",
         "token_kind": None},
    ("control", "flow-vla-planted-always", "fidelity"):
        {"offline_rows": 200000, "seed": 0, "sites": ["expert.blocks.3.hook_resid_post"], "token_kind": None},
    ("control", "flow-vla-planted-always", "zero_out"):
        {"control_seed": 0, "k": 3, "matched_controls": [], "rankings": ["event_aligned", "window_mean", "task_mean",
         "random_alive", "attribution"], "seed": 0, "site": "expert.blocks.3.hook_resid_post", "token_kind": None},
    ("control", "flow-vla-planted-always", "calibration"):
        {"k": 3, "member_cos": 0.4, "min_cos": 0.5, "seed": 0, "site": "expert.blocks.3.hook_resid_post",
         "token_kind": None},
    ("paper", "flow-vla", "fidelity"):
        {"offline_rows": 200000, "seed": 0, "sites": ["expert.blocks.3.hook_resid_post",
         "expert.blocks.0.hook_resid_post", "expert.blocks.1.hook_resid_post", "expert.blocks.2.hook_resid_post",
         "backbone.blocks.0.hook_resid_post", "backbone.blocks.1.hook_resid_post",
         "backbone.blocks.2.hook_resid_post"], "token_kind": None},
    ("paper", "flow-vla", "zero_out"):
        {"control_seed": 0, "k": 3, "matched_controls": ["event_aligned", "window_mean", "task_mean", "attribution"],
         "rankings": ["event_aligned", "window_mean", "task_mean", "random_alive", "attribution"], "seed": 0, "site":
         "expert.blocks.3.hook_resid_post", "token_kind": None},
    ("paper", "flow-vla", "calibration"):
        "skipped",
    ("paper", "flow-vla", "zero_out_streams"):
        {"k": 3, "matched_controls": ["event_aligned", "window_mean", "task_mean", "attribution"], "seed": 0,
         "token_kind": None},
    ("paper", "flow-vla", "alpha_sweep"):
        {"alphas": [0.0, 0.25, 0.5, 0.75, 1.0], "k": 3, "rankings": ["event_aligned", "window_mean", "task_mean",
         "random_alive"], "seed": 0, "site": "expert.blocks.3.hook_resid_post", "token_kind": None},
    ("paper", "flow-vla", "target_offtarget"):
        {"clusters_per_task": 3, "seed": 0, "site": "expert.blocks.3.hook_resid_post", "token_kind": None},
    ("paper", "flow-vla", "phase_gated"):
        {"k": 3, "phases": 2, "seed": 0, "site": "expert.blocks.3.hook_resid_post", "token_kind": None},
    ("paper", "flow-vla", "inject"):
        {"align": "auto", "bins": 10, "features": None, "k": 3, "modes": ["all", "features"], "pairs": None, "seed": 0,
         "site": "expert.blocks.3.hook_resid_post", "token_kind": None},
    ("paper", "flow-vla", "joint_dropout"):
        {"dose_controls": True, "dose_fractions": [], "dose_site": "expert.blocks.3.hook_resid_post", "n_features":
         16, "seed": 0, "seeds": [0, 1, 2], "sites": ["expert.blocks.3.hook_resid_post",
         "expert.blocks.0.hook_resid_post", "expert.blocks.1.hook_resid_post", "expert.blocks.2.hook_resid_post",
         "backbone.blocks.0.hook_resid_post", "backbone.blocks.1.hook_resid_post",
         "backbone.blocks.2.hook_resid_post"], "token_kind": None},
    ("paper", "flow-vla", "steering"):
        {"alpha": None, "feature": None, "random_seeds": [0], "rho": 1.54, "seed": 0, "site":
         "expert.blocks.3.hook_resid_post", "token_kind": None},
    ("paper", "flow-vla", "probes"):
        {"C": 1.0, "aggregation": "kind_mean:action", "folds": 5, "seed": 0, "sites":
         ["expert.blocks.3.hook_resid_post", "expert.blocks.0.hook_resid_post", "expert.blocks.1.hook_resid_post",
         "expert.blocks.2.hook_resid_post", "backbone.blocks.0.hook_resid_post", "backbone.blocks.1.hook_resid_post",
         "backbone.blocks.2.hook_resid_post"]},
    ("paper", "flow-vla", "gallery"):
        {"n_features": 2, "n_frames": 6},
    ("paper", "token-vla", "fidelity"):
        {"offline_rows": 200000, "seed": 0, "sites": ["backbone.blocks.3.hook_resid_post",
         "backbone.blocks.0.hook_resid_post", "backbone.blocks.1.hook_resid_post",
         "backbone.blocks.2.hook_resid_post", "backbone.blocks.3.hook_mlp_out"], "token_kind": "predicts_action"},
    ("paper", "token-vla", "zero_out"):
        {"control_seed": 0, "k": 5, "matched_controls": ["event_aligned", "window_mean", "task_mean", "attribution"],
         "rankings": ["event_aligned", "window_mean", "task_mean", "random_alive", "attribution"], "seed": 0, "site":
         "backbone.blocks.3.hook_resid_post", "token_kind": "predicts_action"},
    ("paper", "token-vla", "primary_contrast"):
        {"against": "task_mean", "alpha": 0.05, "k": 5, "ranking": "event_aligned", "seed": 0, "site":
         "backbone.blocks.3.hook_resid_post", "token_kind": "predicts_action"},
    ("paper", "token-vla", "calibration"):
        "skipped",
    ("paper", "token-vla", "alpha_sweep"):
        {"alphas": [0.0, 0.25, 0.5, 0.75, 1.0], "k": 5, "rankings": ["event_aligned", "window_mean", "task_mean",
         "random_alive"], "seed": 0, "site": "backbone.blocks.3.hook_resid_post", "token_kind": "predicts_action"},
    ("paper", "token-vla", "target_offtarget"):
        {"clusters_per_task": 3, "seed": 0, "site": "backbone.blocks.3.hook_resid_post", "token_kind":
         "predicts_action"},
    ("paper", "token-vla", "phase_gated"):
        {"k": 5, "phases": 2, "seed": 0, "site": "backbone.blocks.3.hook_resid_post", "token_kind": "predicts_action"},
    ("paper", "token-vla", "inject"):
        {"align": "auto", "bins": 10, "features": None, "k": 5, "modes": ["all", "features"], "pairs": None, "seed": 0,
         "site": "backbone.blocks.3.hook_resid_post", "token_kind": "predicts_action"},
    ("paper", "token-vla", "joint_dropout"):
        {"dose_controls": True, "dose_fractions": [], "dose_site": "backbone.blocks.3.hook_resid_post", "n_features":
         16, "seed": 0, "seeds": [0, 1, 2], "sites": ["backbone.blocks.3.hook_resid_post",
         "backbone.blocks.0.hook_resid_post", "backbone.blocks.1.hook_resid_post",
         "backbone.blocks.2.hook_resid_post", "backbone.blocks.3.hook_mlp_out"], "token_kind": "predicts_action"},
    ("paper", "token-vla", "steering"):
        {"alpha": None, "feature": None, "random_seeds": [0], "rho": 1.54, "seed": 0, "site":
         "backbone.blocks.3.hook_resid_post", "token_kind": "predicts_action"},
    ("paper", "token-vla", "hook_sites"):
        {"k": 5, "sites": ["backbone.blocks.3.hook_resid_post", "backbone.blocks.3.hook_mlp_out"], "token_kind":
         "predicts_action"},
    ("paper", "token-vla", "probes"):
        {"C": 1.0, "aggregation": "kind_mean:action", "folds": 5, "seed": 0, "sites":
         ["backbone.blocks.3.hook_resid_post", "backbone.blocks.0.hook_resid_post",
         "backbone.blocks.1.hook_resid_post", "backbone.blocks.2.hook_resid_post", "backbone.blocks.3.hook_mlp_out"]},
    ("paper", "token-vla", "gallery"):
        {"n_features": 2, "n_frames": 6},
}
# Sections of experiments registered after HEAD 6b44b10, and where each profile sets them
NEW_SECTIONS = {"phase_gated": {"quick": {"enabled": False}, "replicate": {"enabled": False},
                                "control": {"enabled": False}, "standard": {"phases": 1}},
                "inject": {"paper": {"enabled": True}},  # off by default (time), on in the paper profile only
                # a section since 2026-12-25 (the zero-out's controls unless set); standard sets none there
                "zero_out_streams": {"standard": {"matched_controls": []}, "quick": {"matched_controls": []}}}
# Each profile's experiments settings under HEAD 6b44b10, in the flat shape (ExperimentSettings.model_dump(mode="json"))
OLD_FLAT = {
    "quick":
        {"alpha_rankings": ["event_aligned"], "alphas": [0.0, 0.5, 1.0], "batch_size": 6, "episodes_per_task": 6,
         "fidelity": True, "gallery_features": 1, "gallery_frames": 6, "group_rows": None, "hook_sites": False,
         "joint_dropout_dose_fractions": [0.25], "joint_dropout_features": 16, "joint_dropout_seeds": [0],
         "joint_dropout_sites": "intervention", "matched_controls": ["event_aligned", "task_mean"], "max_steps": None,
         "parity": {"seeds": 3, "skip": False, "steps": 5, "tolerance": 0.0001}, "primary": {"against": "task_mean",
         "alpha": 0.05, "policy": "token-vla", "ranking": "event_aligned", "replicates": [], "site":
         "backbone.blocks.3.hook_resid_post"}, "probe_folds": 3, "probes": True, "seed": 0, "seed_base": 0,
         "steering": True, "steering_alpha": None, "steering_random_seeds": [0], "steering_rho": 1.54,
         "target_offtarget_clusters_per_task": 1, "tasks": None, "zero_out": True},
    "standard":
        {"alpha_rankings": ["event_aligned", "random_alive"], "alphas": [0.0, 0.5, 1.0], "batch_size": 10,
         "episodes_per_task": 10, "fidelity": True, "gallery_features": 0, "gallery_frames": 6, "group_rows": None,
         "hook_sites": False, "joint_dropout_dose_fractions": [0.25], "joint_dropout_features": 16,
         "joint_dropout_seeds": [0, 1], "joint_dropout_sites": "all", "matched_controls": ["event_aligned",
         "window_mean", "task_mean", "attribution"], "max_steps": None, "parity": {"seeds": 3, "skip": False, "steps":
         5, "tolerance": 0.0001}, "primary": {"against": "task_mean", "alpha": 0.05, "policy": "token-vla", "ranking":
         "event_aligned", "replicates": [], "site": "backbone.blocks.3.hook_resid_post"}, "probe_folds": 3, "probes":
         True, "seed": 0, "seed_base": 0, "steering": False, "steering_alpha": None, "steering_random_seeds": [0],
         "steering_rho": 1.54, "target_offtarget_clusters_per_task": 0, "tasks": None, "zero_out": True},
    "replicate":
        {"alpha_rankings": ["event_aligned", "window_mean", "task_mean", "random_alive"], "alphas": [], "batch_size":
         10, "episodes_per_task": 10, "fidelity": True, "gallery_features": 0, "gallery_frames": 6, "group_rows":
         None, "hook_sites": False, "joint_dropout_dose_fractions": [], "joint_dropout_features": 16,
         "joint_dropout_seeds": [], "joint_dropout_sites": "all", "matched_controls": ["event_aligned", "task_mean"],
         "max_steps": None, "parity": {"seeds": 3, "skip": False, "steps": 5, "tolerance": 0.0001}, "primary":
         {"against": "task_mean", "alpha": 0.05, "policy": "token-vla", "ranking": "event_aligned", "replicates":
         ["token-vla-seed1", "token-vla-seed2"], "site": "backbone.blocks.3.hook_resid_post"}, "probe_folds": 5,
         "probes": False, "seed": 0, "seed_base": 0, "steering": False, "steering_alpha": None,
         "steering_random_seeds": [0], "steering_rho": 1.54, "target_offtarget_clusters_per_task": 0, "tasks": None,
         "zero_out": True},
    "control":
        {"alpha_rankings": ["event_aligned", "window_mean", "task_mean", "random_alive"], "alphas": [], "batch_size":
         10, "episodes_per_task": 10, "fidelity": True, "gallery_features": 0, "gallery_frames": 6, "group_rows":
         None, "hook_sites": False, "joint_dropout_dose_fractions": [], "joint_dropout_features": 16,
         "joint_dropout_seeds": [], "joint_dropout_sites": "all", "matched_controls": [], "max_steps": None, "parity":
         {"seeds": 3, "skip": False, "steps": 5, "tolerance": 0.0001}, "primary": None, "probe_folds": 5, "probes":
         False, "seed": 0, "seed_base": 0, "steering": False, "steering_alpha": None, "steering_random_seeds": [0],
         "steering_rho": 1.54, "target_offtarget_clusters_per_task": 0, "tasks": None, "zero_out": True},
    "paper":
        {"alpha_rankings": ["event_aligned", "window_mean", "task_mean", "random_alive"], "alphas": [0.0, 0.25, 0.5,
         0.75, 1.0], "batch_size": 10, "episodes_per_task": 50, "fidelity": True, "gallery_features": 2,
         "gallery_frames": 6, "group_rows": None, "hook_sites": True, "joint_dropout_dose_fractions": [],
         "joint_dropout_features": 16, "joint_dropout_seeds": [0, 1, 2], "joint_dropout_sites": "all",
         "matched_controls": ["event_aligned", "window_mean", "task_mean", "attribution"], "max_steps": None,
         "parity": {"seeds": 3, "skip": False, "steps": 5, "tolerance": 0.0001}, "primary": {"against": "task_mean",
         "alpha": 0.05, "policy": "token-vla", "ranking": "event_aligned", "replicates": [], "site":
         "backbone.blocks.3.hook_resid_post"}, "probe_folds": 5, "probes": True, "seed": 0, "seed_base": 0,
         "steering": True, "steering_alpha": None, "steering_random_seeds": [0], "steering_rho": 1.54,
         "target_offtarget_clusters_per_task": 3, "tasks": None, "zero_out": True},
}


def study_configs(cfg: StudyConfig) -> dict[tuple[str, str, str], object]:
    """(profile, policy, experiment) -> the Config the study runs, for every enabled experiment (running order)."""
    out: dict[tuple[str, str, str], object] = {}
    for plan in sorted(cfg.policies, key=lambda p: p.name):
        ex = SimpleNamespace(x=cfg.experiments, plan=plan, main_site=plan.main_site)
        for name in enabled_experiments(cfg, plan):
            make = get_experiment(name).study_config
            assert make is not None, name
            try:
                out[(cfg.profile, plan.name, name)] = make(ex).model_dump(mode="json")  # pyright: ignore[reportArgumentType]
            except ExperimentSkipped:
                out[(cfg.profile, plan.name, name)] = "skipped"
    return out


@pytest.mark.parametrize("profile", PROFILES)
def test_every_profile_resolves_the_configs_it_did(profile):
    cfg = profile_config(profile)
    got = study_configs(cfg)
    want = {k: v for k, v in OLD_CONFIGS.items() if k[0] == profile}
    assert list(got) == list(want)  # the same experiments, in the same order
    assert got == want
    # the flat keys of earlier configs read back as they did, and the old flat settings resolve to the same sections
    old = OLD_FLAT[profile]
    for key, value in old.items():
        got_value = getattr(cfg.experiments, key)
        assert (got_value.model_dump(mode="json") if isinstance(got_value, BaseModel) else got_value) == value, key
    new = {name: by_profile.get(profile, {}) for name, by_profile in NEW_SECTIONS.items()}
    assert ExperimentSettings(**old, **new).model_dump(mode="json") == cfg.experiments.model_dump(mode="json")


def test_the_flat_keys_map_to_fields_of_their_sections():
    x = ExperimentSettings()
    for key, (name, field) in FLAT_KEYS.items():
        assert name in EXPERIMENTS and field in type(x.section(name)).model_fields, key
        assert study_default(key) == getattr(x.section(name), field)
    assert study_default("alphas") == [0.0, 0.25, 0.5, 0.75, 1.0] and study_default("seed") == 0


def test_a_section_round_trips_through_a_config_file(tmp_path):
    text = ("experiments: {episodes_per_task: 10, alpha_sweep: {alphas: [0, 0.5, 1]},\n"
            "              joint_dropout: {features: 8, seeds: [0]}, zero_out: {enabled: false}}\n")
    (tmp_path / "study.yaml").write_text(text)
    cfg = load_config("quick", tmp_path / "study.yaml")
    x = cfg.experiments
    assert x.episodes_per_task == 10 and x.section("alpha_sweep").alphas == [0.0, 0.5, 1.0]
    assert x.section("joint_dropout").features == 8 and x.section("joint_dropout").seeds == [0]
    assert x.section("joint_dropout").sites == "intervention"  # the quick profile's, under the file's fields
    assert not x.section("zero_out").enabled and not x.zero_out
    dumped = cfg.model_dump(mode="json")
    assert dumped["experiments"]["alpha_sweep"] == {"alphas": [0.0, 0.5, 1.0], "rankings": ["event_aligned"]}
    assert list(dumped["experiments"])[-len(EXPERIMENTS):] == list(EXPERIMENTS)  # one section per experiment
    (tmp_path / "saved.json").write_text(json.dumps(dumped))
    assert load_config("standard", tmp_path / "saved.json").model_dump(mode="json") == dumped  # it names its profile
    assert StudyConfig.model_validate(dumped) == cfg


def test_flat_keys_in_a_config_file_read_as_their_sections(tmp_path):
    flat = {"experiments": {"alphas": [0.5], "alpha_rankings": ["task_mean"], "zero_out": False, "steering_rho": 2.0,
                            "joint_dropout_seeds": [1]}}
    nested = {"experiments": {"alpha_sweep": {"alphas": [0.5], "rankings": ["task_mean"]}, "zero_out": {"enabled": False},
                              "steering": {"rho": 2.0}, "joint_dropout": {"seeds": [1]}}}
    (tmp_path / "flat.yaml").write_text(yaml.safe_dump(flat))
    (tmp_path / "nested.json").write_text(json.dumps(nested))
    a, b = load_config("standard", tmp_path / "flat.yaml"), load_config("standard", tmp_path / "nested.json")
    assert a.model_dump(mode="json") == b.model_dump(mode="json")
    assert a.experiments.alphas == [0.5] and a.experiments.section("steering").rho == 2.0
    assert a.experiments.section("joint_dropout").dose_fractions == [0.25]  # the profile's, kept
    # a flat key beside other fields of its section
    x = ExperimentSettings(alphas=[0.0], alpha_sweep={"rankings": ["random_alive"]})
    assert x.section("alpha_sweep").model_dump() == {"alphas": [0.0], "rankings": ["random_alive"]}


def test_a_field_set_both_flat_and_in_its_section_is_refused(tmp_path):
    with pytest.raises(ValidationError, match=r"experiments\.alphas and experiments\.alpha_sweep\.alphas are both set"):
        ExperimentSettings(alphas=[0.0], alpha_sweep={"alphas": [1.0]})
    (tmp_path / "both.yaml").write_text("experiments: {probe_folds: 4, probes: {folds: 3}}\n")
    with pytest.raises(ValueError, match=r"experiments\.probe_folds and experiments\.probes\.folds"):
        load_config("quick", tmp_path / "both.yaml")
    # the profile's own sections are not the file's: a flat key in a file over a profile is read, not refused
    (tmp_path / "flat.yaml").write_text("experiments: {probe_folds: 4}\n")
    assert load_config("quick", tmp_path / "flat.yaml").experiments.section("probes").folds == 4


def test_unknown_keys_are_refused_naming_the_section_and_its_fields():
    with pytest.raises(ValidationError, match=r"experiments\.alpha_sweep: unknown fields \['alpha'\]; its fields: "
                                              r"alphas, rankings"):
        ExperimentSettings(alpha_sweep={"alpha": [0.5]})
    with pytest.raises(ValidationError, match=r"experiments\.calibration: unknown fields \['k'\]; its fields: \(none\)"):
        ExperimentSettings(calibration={"k": 3})
    with pytest.raises(ValidationError, match=r"unknown keys \['telepathy'\].*sections: fidelity, zero_out"):
        ExperimentSettings(telepathy={"on": True})
    with pytest.raises(ValidationError, match=r"experiments\.joint_dropout: features: Input should be greater than 0"):
        ExperimentSettings(joint_dropout={"features": 0})
    with pytest.raises(ValidationError, match="group_rows = 4 is smaller than batch_size = 6"):
        ExperimentSettings(batch_size=6, group_rows=4)


class ToySettings(BaseModel):
    model_config = ConfigDict(extra="forbid")
    level: int = Field(default=1, gt=0)
    on: bool = False


class ToyConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    site: str
    level: int = 1


def _toy_config(ex) -> ToyConfig:
    return ToyConfig(site=ex.main_site, level=ex.x.section("toy_dial").level)


TOY = ExperimentSpec(name="toy_dial", title="A toy experiment of another package.", Config=ToyConfig,
                     settings=ToySettings, study_config=_toy_config, study=lambda ex: "done",
                     enabled=lambda x, plan: x.section("toy_dial").on)


def test_an_experiment_of_another_package_takes_its_section():
    before = ExperimentSettings()
    register_experiment(TOY)
    try:
        cfg = profile_config("quick")  # built after the registration: its section at its defaults
        assert cfg.experiments.section("toy_dial") == ToySettings() == before.section("toy_dial")
        assert "toy_dial" not in before.model_dump()
        assert "toy_dial" not in enabled_experiments(cfg, cfg.policies[0])
        data = cfg.model_dump(mode="json")
        data["experiments"]["toy_dial"] = {"level": 3, "on": True}
        cfg = StudyConfig.model_validate(data)
        assert cfg.experiments.section("toy_dial").level == 3
        assert enabled_experiments(cfg, cfg.policies[0])[-1] == "toy_dial"
        ex = SimpleNamespace(x=cfg.experiments, plan=cfg.policies[0], main_site="s")
        assert get_experiment("toy_dial").study_config(ex) == ToyConfig(site="s", level=3)  # pyright: ignore[reportOptionalCall]
        with pytest.raises(ValidationError, match=r"experiments\.toy_dial: unknown fields \['lvl'\]; its fields: level, on"):
            ExperimentSettings(toy_dial={"lvl": 2})
        with pytest.raises(ValidationError, match=r"experiments\.toy_dial: level: Input should be greater than 0"):
            ExperimentSettings(toy_dial={"level": 0})
    finally:
        unregister_experiment("toy_dial")
    with pytest.raises(ValidationError, match=r"unknown keys \['toy_dial'\]"):
        ExperimentSettings(toy_dial={"level": 2})
    for taken in ("seed", "alphas"):  # a shared setting, a flat key of earlier configs
        with pytest.raises(ExperimentError, match="is a key of the study's experiments settings"):
            register_experiment(ExperimentSpec(name=taken, title="t", Config=ToyConfig, study=TOY.study,
                                               enabled=TOY.enabled))


def test_a_study_saved_with_flat_keys_resumes(tmp_path):
    cfg = profile_config("quick")
    prepare_run(tmp_path, cfg)
    saved = tmp_path / "demo" / "config.json"
    meta = json.loads(saved.read_text())
    meta["config"]["experiments"] = OLD_FLAT["quick"]  # as HEAD 6b44b10 saved it
    saved.write_text(json.dumps(meta))
    (tmp_path / "token-vla" / "rollouts").mkdir(parents=True)  # a stage wrote into the run: the config is pinned
    prepare_run(tmp_path, cfg)  # the same settings: resumed
    register_experiment(TOY)
    try:
        prepare_run(tmp_path, profile_config("quick"))  # another package's section at its defaults changes nothing
    finally:
        unregister_experiment("toy_dial")
    changed = cfg.model_copy(update={"experiments": ExperimentSettings(**{**OLD_FLAT["quick"], "alphas": [0.0]})})
    with pytest.raises(RunDirError, match=r"keys differ: experiments\.alpha_sweep\.alphas"):
        prepare_run(tmp_path, changed)


def test_the_other_streams_controls_are_their_sections_else_the_zero_outs():
    """experiments.zero_out_streams.matched_controls: unset, the zero-out section's; [] (the standard profile),
    none; a list, that list."""
    base = profile_config("quick").model_dump(mode="json")
    flow = [p for p in profile_config("quick").policies if p.name == "flow-vla"][0]

    def streams(section: dict | None) -> list[str]:
        exp = dict(base["experiments"])
        exp["zero_out"] = {**exp["zero_out"], "matched_controls": ["event_aligned", "window_mean"]}
        exp["zero_out_streams"] = section if section is not None else {"matched_controls": None}
        cfg = StudyConfig.model_validate({**base, "experiments": exp})
        ex = SimpleNamespace(x=cfg.experiments, plan=flow, main_site=flow.main_site)
        return get_experiment("zero_out_streams").study_config(ex).matched_controls  # pyright: ignore[reportOptionalCall]

    assert streams(None) == ["event_aligned", "window_mean"]
    assert streams({"matched_controls": []}) == []
    assert streams({"matched_controls": ["task_mean"]}) == ["task_mean"]
    assert [p for p in profile_config("standard").policies if p.name == "flow-vla"]
    for name in ("quick", "standard"):
        assert profile_config(name).experiments.section("zero_out_streams").matched_controls == []

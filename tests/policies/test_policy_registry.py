"""The policy registry, the Policy class checks, declared streams, and stages that take an env factory."""

from __future__ import annotations

import json
import types
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pytest
import torch
from torch import nn

from eventsae.policies.base import (
    Policy,
    PolicyConfig,
    PolicyError,
    build_policy,
    load_policy,
    policy_config,
    register_policy,
    registered_kinds,
)
from eventsae.policies.builtin.common import StateScaler, build_instruction_tokenizer
from eventsae.protocols import PolicyLike, RolloutEnv
from eventsae.sites import ForwardInfo, SiteError, SiteRecorder, capture, declared_streams, patch

INSTR = ["reach the goal", "push the puck to the goal"]


class TinyMLPConfig(PolicyConfig):
    kind: Literal["tiny-mlp"] = "tiny-mlp"
    hidden: int = 8


class _Block(nn.Module):
    def __init__(self, d: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(d, d), nn.Tanh())

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return h + self.mlp(h)


@register_policy("tiny-mlp", config=TinyMLPConfig)
class TinyMLPPolicy(Policy):
    """State [B, state_dim] -> one token through ``n_layers`` residual MLP blocks -> actions [B, action_dim]."""

    streams = ("trunk",)

    def __init__(self, config: TinyMLPConfig, tokenizer, scaler, instructions):
        super().__init__(config, tokenizer, scaler, instructions)
        self.state_in = nn.Linear(config.state_dim, config.hidden)
        self.blocks = nn.ModuleList([_Block(config.hidden) for _ in range(config.n_layers)])
        self.head = nn.Linear(config.hidden, config.action_dim)

    def layer_paths(self, stream: str) -> str:
        return "blocks"

    def stream_dim(self, stream: str) -> int:
        return self.config.hidden

    def actions_of(self, state: torch.Tensor) -> torch.Tensor:
        h = self.state_in(state)[:, None]  # [B, 1, hidden]
        for block in self.blocks:
            h = block(h)
        return torch.tanh(self.head(h[:, 0]))

    def act(self, obs, slots: np.ndarray | None = None) -> np.ndarray:
        slots = np.arange(len(obs.instruction)) if slots is None else np.asarray(slots)
        self._info["trunk"] = ForwardInfo("trunk", int(obs.step), 0, np.array(["state"]), np.array([-1]), slots)
        try:
            with torch.no_grad():
                return self.actions_of(self.state_tensor(obs)).numpy().astype(np.float32)
        finally:
            self._info.pop("trunk", None)

    def imitation_loss(self, batch, train, generator) -> torch.Tensor:
        return torch.nn.functional.mse_loss(self.actions_of(batch.state), batch.actions)


def tiny_mlp(seed: int = 0) -> TinyMLPPolicy:
    torch.manual_seed(seed)
    cfg = TinyMLPConfig(name="tiny-mlp", n_layers=2)
    dim = cfg.state_dim
    return build_policy(cfg, build_instruction_tokenizer(INSTR), StateScaler(np.zeros(dim), np.ones(dim)), INSTR).eval()


def test_a_policy_registered_outside_the_package_loads_by_its_saved_kind(tmp_path, obs4):
    pol = tiny_mlp(seed=1)
    assert "tiny-mlp" in registered_kinds() and TinyMLPPolicy.kind == "tiny-mlp"
    pol.save(tmp_path / "ckpt")
    assert json.loads((tmp_path / "ckpt" / "config.json").read_text())["policy"]["kind"] == "tiny-mlp"
    loaded = load_policy(tmp_path / "ckpt")
    assert type(loaded) is TinyMLPPolicy and isinstance(loaded.config, TinyMLPConfig)
    assert isinstance(loaded, PolicyLike)
    np.testing.assert_array_equal(pol.act(obs4), loaded.act(obs4))
    # a stream name of its own choosing is a valid site stream
    rec = SiteRecorder()
    with capture(loaded, ["trunk.blocks.1.hook_resid_post", "trunk.blocks.0.hook_mlp_out"], rec):
        loaded.act(obs4)
    assert [(f.site, f.shape) for f in rec.fired] == [("trunk.blocks.0.hook_mlp_out", (4, 1, 8)),
                                                      ("trunk.blocks.1.hook_resid_post", (4, 1, 8))]
    with patch(loaded, "trunk.blocks.1.hook_resid_post", lambda h, info: h * 0):
        zeroed = loaded.act(obs4)
    expected = np.tanh(loaded.head.bias.detach().numpy())[None].repeat(4, 0)
    np.testing.assert_allclose(zeroed, expected, rtol=1e-6)


def test_a_checkpoint_of_an_unregistered_kind_names_the_registered_ones(tmp_path):
    tiny_mlp().save(tmp_path / "ckpt")
    meta = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    meta["policy"]["kind"] = "no-such-kind"
    (tmp_path / "ckpt" / "config.json").write_text(json.dumps(meta))
    with pytest.raises(PolicyError, match="unknown policy kind 'no-such-kind'; registered kinds: .*flow.*token"):
        load_policy(tmp_path / "ckpt")


def test_train_policy_trains_a_registered_kind_through_its_own_loss():
    from eventsae.policies.builtin.train import DemoArrays, TrainConfig, chunk_indices, train_policy

    cfg = TrainConfig(policy={"kind": "tiny-mlp", "hidden": 6, "n_layers": 1}, steps=3, batch_size=4,
                      threads=torch.get_num_threads(), log_every=1)
    assert isinstance(cfg.policy, TinyMLPConfig) and cfg.model_dump()["policy"]["hidden"] == 6
    assert TrainConfig.model_validate_json(cfg.model_dump_json()) == cfg
    rng = np.random.default_rng(0)
    n = 12
    demos = DemoArrays(image=rng.integers(0, 255, (n, 64, 64, 3), dtype=np.uint8),
                       state_raw=rng.random((n, cfg.policy.state_dim)).astype(np.float32),
                       action=rng.uniform(-1, 1, (n, 4)).astype(np.float32),
                       chunk_index=chunk_indices(np.repeat([0, 1], 6), 1),
                       task=np.array(["reach-v3"] * n, dtype=object))
    pol, log = train_policy(cfg, demos, {"reach-v3": INSTR})
    assert type(pol) is TinyMLPPolicy and pol.config.hidden == 6
    assert [h["step"] for h in log["history"]] == [0, 1, 2] and all(np.isfinite(h["loss"]) for h in log["history"])


def test_built_in_configs_are_their_kinds_config_classes():
    from eventsae.policies.builtin.flow_vla import FlowVLA, FlowVLAConfig
    from eventsae.policies.builtin.token_vla import TokenVLA, TokenVLAConfig

    assert type(policy_config({"kind": "flow"})) is FlowVLAConfig and FlowVLA.config_class is FlowVLAConfig
    assert type(policy_config({"kind": "token"})) is TokenVLAConfig and TokenVLA.config_class is TokenVLAConfig
    assert policy_config({"kind": "flow"}).action_chunk_len == 8 and TokenVLAConfig().action_chunk_len == 1
    with pytest.raises(PolicyError, match="needs a TokenVLAConfig"):
        build_policy(PolicyConfig(kind="token"), build_instruction_tokenizer(INSTR),
                     StateScaler(np.zeros(7), np.ones(7)), INSTR)


def _policy_class(name: str, streams, *, without: str = "", **class_kwargs) -> type:
    """A Policy subclass named ``name`` declaring ``streams`` and every abstract method except ``without``."""
    methods = dict(layer_paths=lambda self, s: "blocks", stream_dim=lambda self, s: 8,
                   act=lambda self, obs, slots=None: np.zeros((len(obs.instruction), 4), np.float32),
                   imitation_loss=lambda self, batch, train, gen: torch.zeros(()))
    body = {k: v for k, v in methods.items() if k != without}
    if streams is not None:
        body["streams"] = streams
    return types.new_class(name, (class_kwargs.pop("base", Policy),), class_kwargs, lambda ns: ns.update(body))


def test_a_policy_class_without_streams_or_methods_fails_when_created():
    with pytest.raises(TypeError, match="NoStreams must declare streams"):
        _policy_class("NoStreams", None)
    with pytest.raises(TypeError, match="BadStream must declare streams"):
        _policy_class("BadStream", ("Back.bone",))
    with pytest.raises(TypeError, match="NoAct does not implement act"):
        _policy_class("NoAct", ("backbone",), without="act")
    base = _policy_class("PartialBase", None, without="act", abstract=True)  # an intermediate base is allowed
    assert issubclass(_policy_class("Complete", ("backbone",), base=base), Policy)
    with pytest.raises(TypeError, match="Incomplete does not implement act"):
        types.new_class("Incomplete", (base,), {}, lambda ns: ns.update(streams=("backbone",)))


def test_register_policy_refuses_mismatched_config_and_a_taken_kind():
    with pytest.raises(TypeError, match="TinyMLPConfig.kind must default to 'other'"):
        register_policy("other", config=TinyMLPConfig)
    from eventsae.policies.builtin.token_vla import TokenVLAConfig

    impostor = type("TinyMLPImpostor", (TinyMLPPolicy,), {})
    with pytest.raises(PolicyError, match="'token' is already registered to eventsae.policies.builtin.token_vla.modeling"):
        register_policy("token", config=TokenVLAConfig)(impostor)


def test_a_site_on_an_undeclared_stream_names_the_declared_streams(tiny_policy):
    flow = tiny_policy("flow")
    with pytest.raises(SiteError, match=r"no stream 'vision' .*declared streams: backbone, expert"):
        with capture(flow, ["vision.blocks.0.hook_resid_post"], SiteRecorder()):
            pass
    with pytest.raises(SiteError, match=r"no stream 'backbone' .*declared streams: trunk"):
        tiny_mlp().site_module_path("backbone.blocks.0.hook_resid_post")
    with pytest.raises(SiteError, match=r"no site 'trunk.blocks.5.hook_resid_post'; valid sites: trunk.blocks.0"):
        tiny_mlp().site_module_path("trunk.blocks.5.hook_resid_post")


def test_a_hooked_policy_without_streams_uses_the_streams_of_its_sites():
    class Hooked:
        def sites(self):
            return ["arm.blocks.0.hook_resid_post", "eye.blocks.0.hook_resid_post", "arm.blocks.1.hook_mlp_out"]

    assert declared_streams(Hooked()) == ("arm", "eye")
    assert declared_streams(tiny_mlp()) == ("trunk",)


@dataclass
class _PointObs:
    image: np.ndarray
    proprio: np.ndarray
    ee_pos: np.ndarray
    gripper: np.ndarray
    obj_pos: np.ndarray
    goal_pos: np.ndarray
    success: np.ndarray
    step: int
    instruction: list[str]
    task: str


class PointEnv:
    """n points at the origin; an episode succeeds once its point is 0.1 from the goal (0.2, 0, 0)."""

    action_dim, image_size, state_dim, max_steps = 4, 8, 3, 6

    def __init__(self, task: str, n: int):
        self.task, self.n, self.closed = task, n, False

    def _obs(self) -> _PointObs:
        n = self.n
        return _PointObs(image=np.zeros((n, 8, 8, 3), np.uint8), proprio=np.c_[self.ee, np.ones(n)].astype(np.float32),
                         ee_pos=self.ee.copy(), gripper=np.ones(n, np.float32), obj_pos=self.ee.copy(),
                         goal_pos=np.tile([0.2, 0.0, 0.0], (n, 1)), success=self.success.copy(), step=self.t,
                         instruction=["reach the goal"] * n, task=self.task)

    def reset(self, variations, seeds) -> _PointObs:
        self.ee, self.success, self.t = np.zeros((self.n, 3)), np.zeros(self.n, bool), 0
        return self._obs()

    def step(self, actions, active=None) -> _PointObs:
        self.ee = self.ee + 0.05 * np.clip(np.asarray(actions)[:, :3], -1, 1)
        self.success |= np.linalg.norm(self.ee - [0.2, 0.0, 0.0], axis=1) < 0.1
        self.t += 1
        return self._obs()

    def get_states(self) -> np.ndarray:
        return self.ee.copy()

    def close(self) -> None:
        self.closed = True


def test_evaluate_policy_simulates_with_the_given_env_factory():
    from eventsae.policies.evaluate import evaluate_policy

    built: list[PointEnv] = []

    def factory(task: str, n: int) -> PointEnv:
        built.append(PointEnv(task, n))
        return built[-1]

    assert isinstance(PointEnv("t", 1), RolloutEnv)
    metrics = evaluate_policy(tiny_mlp(), ["reach-v3", "push-v3"], 3, batch_size=2, env_factory=factory)
    assert [(e.task, e.n) for e in built] == [("reach-v3", 2), ("reach-v3", 1), ("push-v3", 2), ("push-v3", 1)]
    assert all(e.closed for e in built)
    assert {t: m["episodes"] for t, m in metrics["tasks"].items()} == {"reach-v3": 3, "push-v3": 3}
    assert 0 < metrics["tasks"]["reach-v3"]["mean_steps"] <= PointEnv.max_steps


@dataclass
class _PhasedObs(_PointObs):
    phases: np.ndarray | None = None


class PhasedPointEnv(PointEnv):
    """PointEnv reporting phases: reached within 0.18 of the goal, grasped/lifted never, placed = success."""

    def _obs(self) -> _PhasedObs:  # type: ignore[override]
        base = super()._obs()
        near = np.linalg.norm(self.ee - [0.2, 0.0, 0.0], axis=1) < 0.18
        phases = np.stack([near, np.zeros(self.n, bool), np.zeros(self.n, bool), self.success], axis=1)
        return _PhasedObs(**vars(base), phases=phases)


def test_evaluate_policy_reports_the_rates_of_the_tasks_phases():
    from eventsae.policies.evaluate import evaluate_policy

    class Forward:
        def reset(self, n, seeds=None):
            pass

        def act(self, obs, slots=None):
            return np.tile([1.0, 0.0, 0.0, 0.0], (len(obs.instruction), 1)).astype(np.float32)

    metrics = evaluate_policy(Forward(), ["pick-place-v3", "reach-v3"], 2, env_factory=PhasedPointEnv)
    ph = metrics["tasks"]["pick-place-v3"]["phases"]
    # x moves 0.05 a step: 0.15 from the goal after step 1 (reached), 0.1 (float: just below) after step 2 (success)
    assert ph["reached"] == {"rate": 1.0, "mean_step": 1.0} and ph["placed"] == {"rate": 1.0, "mean_step": 2.0}
    assert ph["grasped"] == {"rate": 0.0, "mean_step": None} and ph["lifted"]["rate"] == 0.0
    assert metrics["tasks"]["reach-v3"]["phases"] == {}  # reach hinges on no phase
    plain = evaluate_policy(Forward(), ["pick-place-v3"], 2, env_factory=PointEnv)
    assert plain["tasks"]["pick-place-v3"]["phases"] == {}  # an env without phases reports none


def test_episode_sets_are_disjoint_and_the_study_set_is_the_trials_baseline():
    from eventsae.experiments.context import evaluation_variations
    from eventsae.policies.evaluate import episode_set

    sets = {w: episode_set(w, 2, 50) for w in ("policy", "study", "hidden")}
    assert sets["study"] == (evaluation_variations(range(50)), list(range(50)))
    for a in sets:
        for b in sets:
            if a < b:
                assert not set(sets[a][0]) & set(sets[b][0]), (a, b)
    with pytest.raises(ValueError, match="hidden"):
        episode_set("mine", 0, 1)


def test_band_marks_tasks_outside_it():
    import typer

    from eventsae.cli.policies import _parse_band
    from eventsae.policies.evaluate import in_band, policies_markdown

    metrics = {"mean_sr": 0.6, "tasks": {t: {"episodes": 20, "sr": sr, "sr_lo": 0.0, "sr_hi": 1.0, "phases": {}}
                                         for t, sr in (("a", 0.5), ("b", 0.9))}}
    assert in_band(metrics, (0.5, 0.85)) == {"a": True, "b": False}
    md = policies_markdown("p", metrics, "cmd", band=(0.5, 0.85))
    assert "| b | 20 | 90% | [0%, 100%] | **no** |" in md and "| a | 20 | 50% | [0%, 100%] | yes |" in md
    assert _parse_band("0.5,0.85") == (0.5, 0.85) and _parse_band(None) is None
    for bad in ("0.9,0.5", "half", "0.5"):
        with pytest.raises(typer.BadParameter):
            _parse_band(bad)

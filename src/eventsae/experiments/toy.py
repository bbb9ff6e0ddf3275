"""A toy world for exercising the experiment engine without a simulator or a VLA.

``ToyEnv``: a batch of point robots in 3-D that must bring the end effector within
``radius`` of a goal. Task ``reach-right`` puts the goal ~0.35 m along +x, task
``reach-up`` ~0.35 m along +y. Task ``fetch-up`` adds an object and a gripper: the object lies ~0.3 m along +x,
the goal ~0.45 m along +y from the object; a gripper command >= 0.5 within ``GRASP_RADIUS`` of the object grasps
it (one <= 0.25 releases it), a held object moves with the end effector, and success is the object within
``radius`` of the goal. Each slot draws its start, goal and process noise from
its own generator seeded by (seed, variation), so an episode does not depend on the
batch it runs in.

``ToyPolicy``: a hand-wired two-block torch "backbone" over three tokens
(state, text = goal, action query). Block 0 writes the goal offset (goal - ee) into
dims 0..2 of the action token and a few irrelevant "busy" features into dims 5..8;
block 1 writes only into dims 9..15. The action reads dims 0..2 of the action token.
Hook sites: ``backbone.blocks.{0,1}.hook_resid_post`` and ``...hook_mlp_out``. On ``fetch-up`` the text token
holds the object until the end effector is within ``GRASP_RADIUS`` of it and the goal from then on, and the gripper
command (outside the hooked network) closes there: +x carries the approach, +y the carry.

``toy_sae``: an SAE with a known dictionary for that hidden space: feature 2k is +e_k,
2k+1 is -e_k for every dim k (so m = 2 d), encoder = ReLU of the projection with a
small threshold. On ``reach-right`` zeroing feature 0 (+x) on the action token stops
all motion towards the goal (success -> 0) while zeroing the others barely matters. On ``fetch-up`` feature 2 (+y)
matters only once the object is held: in the online phase detector's ``contact`` phase (after the close's
``immobilization`` steps), not in its ``pre_grasp`` (the approach).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from eventsae.layout import RunLayout
from eventsae.sites import ForwardInfo

TOY_D = 16
TOY_TASKS = {"reach-right": np.array([0.35, 0.0, 0.0]), "reach-up": np.array([0.0, 0.35, 0.0])}
# pick-and-carry tasks: (object offset from the start, goal offset from the object)
FETCH_TASKS = {"fetch-up": (np.array([0.30, 0.0, 0.0]), np.array([0.0, 0.45, 0.0]))}
GRASP_RADIUS = 0.03  # the end effector within this of the object grasps it (m)
GRIP_CLOSE, GRIP_OPEN = 0.5, 0.25  # gripper commands that grasp (>=) and release (<=): the keyframes' hysteresis
FEATURE_PLUS_X = 0  # +e_0 in toy_sae
FEATURE_PLUS_Y = 2


@dataclass
class ToyObservation:
    image: np.ndarray  # uint8 [B, 8, 8, 3]
    proprio: np.ndarray  # float32 [B, 4]
    ee_pos: np.ndarray  # [B, 3]
    gripper: np.ndarray  # [B]
    obj_pos: np.ndarray  # [B, 3] (reach tasks: the end effector, as a carried object; fetch: the object)
    goal_pos: np.ndarray  # [B, 3]
    success: np.ndarray  # bool [B], latched
    step: int
    instruction: list[str]
    task: str


class ToyEnv:
    """Vectorised point-robot reaching; see the module docstring."""

    action_dim = 4  # (dx, dy, dz, gripper)
    state_dim = 6  # end effector and goal positions (get_states)

    def __init__(self, task: str, n: int, *, max_steps: int | None = None, speed: float = 0.05, radius: float = 0.04,
                 noise: float = 0.003, step_delay: float = 0.0, image_size: int = 8):
        if task not in TOY_TASKS and task not in FETCH_TASKS:
            raise ValueError(f"unknown toy task {task!r}; tasks: {sorted(TOY_TASKS) + sorted(FETCH_TASKS)}")
        self.fetch = task in FETCH_TASKS
        max_steps = max_steps if max_steps is not None else 40 if self.fetch else 30
        self.task, self.n, self.max_steps, self.image_size = task, int(n), int(max_steps), int(image_size)
        self.speed, self.radius, self.noise, self.step_delay = speed, radius, noise, step_delay
        self._rngs: list[np.random.Generator] = []

    def _obs(self) -> ToyObservation:
        img = np.zeros((self.n, self.image_size, self.image_size, 3), np.uint8)
        return ToyObservation(
            image=img,
            proprio=np.concatenate([self.ee, self.grip[:, None]], axis=1).astype(np.float32),
            ee_pos=self.ee.copy(), gripper=self.grip.copy(), obj_pos=(self.obj if self.fetch else self.ee).copy(),
            goal_pos=self.goal.copy(),
            success=self.success.copy(), step=self.t, instruction=[f"move to the {self.task.split('-')[1]} goal"] * self.n,
            task=self.task,
        )

    def reset(self, variations, seeds) -> ToyObservation:
        seeds = list(seeds)
        variations = list(variations) if variations is not None else [0] * len(seeds)
        if len(seeds) != self.n or len(variations) != self.n:
            raise ValueError(f"ToyEnv({self.task}, n={self.n}) reset with {len(seeds)} seeds, {len(variations)} variations")
        self._rngs = [np.random.default_rng([int(s), int(v)]) for s, v in zip(seeds, variations)]
        if self.fetch:
            return self._reset_fetch()
        offset = TOY_TASKS[self.task]
        starts, goals = [], []
        for rng in self._rngs:
            start = rng.uniform(-0.05, 0.05, 3)
            jitter = np.array([rng.uniform(0, 0.1), rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02)])
            if self.task == "reach-up":
                jitter = jitter[[1, 0, 2]]
            starts.append(start)
            goals.append(start + offset + jitter)
        self.ee, self.goal = np.array(starts), np.array(goals)
        self.grip = np.ones(self.n)
        self.success = np.zeros(self.n, bool)
        self.t = 0
        return self._obs()

    def _reset_fetch(self) -> ToyObservation:
        to_obj, to_goal = FETCH_TASKS[self.task]
        starts, objs, goals = [], [], []
        for rng in self._rngs:
            start = rng.uniform(-0.05, 0.05, 3)
            obj = start + to_obj + np.array([rng.uniform(0, 0.05), 0.0, 0.0])
            starts.append(start)
            objs.append(obj)
            goals.append(obj + to_goal + np.array([0.0, rng.uniform(0, 0.05), 0.0]))
        self.ee, self.obj, self.goal = np.array(starts), np.array(objs), np.array(goals)
        self.held = np.zeros(self.n, bool)
        self.grip = np.ones(self.n)
        self.success = np.zeros(self.n, bool)
        self.t = 0
        return self._obs()

    def get_states(self) -> np.ndarray:
        """float64 [n, 6]: each env's end effector and goal."""
        return np.concatenate([self.ee, self.goal], axis=1)

    def close(self) -> None:
        pass

    def step(self, actions, active=None) -> ToyObservation:
        """``active`` (bool [n], optional): only these envs move (the others hold still)."""
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != (self.n, 4) or not np.all(np.isfinite(a)):
            raise ValueError(f"ToyEnv.step: actions must be finite [{self.n}, 4], got {a.shape}")
        if self.t >= self.max_steps:  # as the real worlds' envs do
            raise RuntimeError(f"{self.task}: episode is over (t = {self.t} = max_steps); call reset")
        run = np.ones(self.n, bool) if active is None else np.asarray(active, bool)
        if self.step_delay:
            time.sleep(self.step_delay)
        for i in np.flatnonzero(run):  # per-env noise streams: an env's path does not depend on the others
            if self.fetch:  # the gripper acts where the end effector is, before it moves
                if not self.held[i] and a[i, 3] >= GRIP_CLOSE and np.linalg.norm(self.ee[i] - self.obj[i]) < GRASP_RADIUS:
                    self.held[i] = True
                elif self.held[i] and a[i, 3] <= GRIP_OPEN:
                    self.held[i] = False
            self.ee[i] = self.ee[i] + self.speed * np.clip(a[i, :3], -1, 1) + self._rngs[i].normal(0, self.noise, 3)
            self.grip[i] = (np.clip(a[i, 3], -1, 1) + 1) / 2
            if self.fetch and self.held[i]:
                self.obj[i] = self.ee[i]
        carried = self.obj if self.fetch else self.ee
        self.success |= np.linalg.norm(carried - self.goal, axis=1) < self.radius
        self.t += 1
        return self._obs()


def make_toy_env(task: str, n: int, **kwargs) -> ToyEnv:
    return ToyEnv(task, n, **kwargs)


class _Mix(nn.Module):
    """Writes (state + text) dims 0..2 into the action token: goal - ee."""

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        out = torch.zeros_like(h)
        out[:, 2, :3] = h[:, 0, :3] + h[:, 1, :3]
        return out


class _BusyMLP(nn.Module):
    """A fixed MLP writing bounded, task-irrelevant values into dims ``dst`` of every token."""

    def __init__(self, dst: slice, seed: int):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        n_out = dst.stop - dst.start
        self.dst = dst
        self.lin = nn.Linear(TOY_D, n_out)
        with torch.no_grad():
            self.lin.weight.copy_(torch.randn(n_out, TOY_D, generator=g) * 2.0)
            self.lin.bias.copy_(torch.randn(n_out, generator=g) * 0.5)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        out = torch.zeros_like(h)
        out[..., self.dst] = 0.3 * torch.tanh(self.lin(h))
        return out


class _Block(nn.Module):
    def __init__(self, mix: bool, dst: slice, seed: int):
        super().__init__()
        self.mix = _Mix() if mix else None
        self.mlp = _BusyMLP(dst, seed)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        if self.mix is not None:
            h = h + self.mix(h)
        return h + self.mlp(h)


class _Backbone(nn.Module):
    def __init__(self):
        super().__init__()
        self.blocks = nn.ModuleList([_Block(True, slice(5, 9), 0), _Block(False, slice(9, 16), 1)])


class _Net(nn.Module):
    def __init__(self):
        super().__init__()
        self.backbone = _Backbone()


class ToyPolicy:
    """The hooked toy policy (see the module docstring); deterministic, batched."""

    TOKEN_KINDS = np.array(["state", "text", "action"])
    name = "toy"
    action_dim = 4  # (dx, dy, dz, gripper), the toy env's
    action_horizon = 1

    def __init__(self, gain: float = 10.0):
        self.net = _Net().eval()
        self.gain = gain
        self._t = 0
        self._n = 0
        self._slots: np.ndarray | None = None

    # HookedPolicy protocol
    def sites(self) -> list[str]:
        return [f"backbone.blocks.{i}.{h}" for i in range(2) for h in ("hook_resid_post", "hook_mlp_out")]

    def site_module_path(self, site: str) -> str:
        _, _, layer, hook = site.split(".")
        return f"backbone.blocks.{layer}" + (".mlp" if hook == "hook_mlp_out" else "")

    def root_module(self) -> nn.Module:
        return self.net

    def site_dim(self, site: str) -> int:
        return TOY_D

    def forward_info(self, stream: str) -> ForwardInfo:
        return ForwardInfo(stream="backbone", step=self._t, call=0, token_kinds=self.TOKEN_KINDS,
                           action_offsets=np.full(3, -1), predicts_action=self.TOKEN_KINDS == "action",
                           batch_slots=np.arange(self._n) if self._slots is None else self._slots)

    # Runner protocol
    def reset(self, n: int, seeds=None) -> None:
        self._n, self._t = int(n), 0

    @staticmethod
    def _fetching(obs) -> np.ndarray | None:
        """bool [B]: on a fetch task, whether each row's end effector is at (or holds) the object; else None."""
        if getattr(obs, "task", None) not in FETCH_TASKS:
            return None
        return np.linalg.norm(np.asarray(obs.ee_pos) - np.asarray(obs.obj_pos), axis=1) < GRASP_RADIUS

    def embed(self, obs) -> torch.Tensor:
        ee = torch.as_tensor(np.asarray(obs.ee_pos), dtype=torch.float32)
        at_obj = self._fetching(obs)
        target = (np.asarray(obs.goal_pos) if at_obj is None
                  else np.where(at_obj[:, None], np.asarray(obs.goal_pos), np.asarray(obs.obj_pos)))
        goal = torch.as_tensor(target, dtype=torch.float32)
        b = ee.shape[0]
        h = torch.zeros(b, 3, TOY_D)
        h[:, 0, :3] = -ee
        h[:, 0, 3] = 1.0
        h[:, 1, :3] = goal
        h[:, 2, 4] = 1.0
        return h

    def hidden(self, obs) -> torch.Tensor:
        """Final hidden states [B, 3, d]."""
        h = self.embed(obs)
        self._n = h.shape[0]
        for block in self.net.backbone.blocks:
            h = block(h)
        return h

    def act(self, obs, slots=None) -> np.ndarray:
        """Actions [B, 4]; ``slots``: which env slot each row is (default 0..B-1)."""
        self._slots = None if slots is None else np.asarray(slots)
        self._t = int(obs.step)  # the env's step, as the real policies report it (acts of one step may be split)
        with torch.inference_mode():
            h = self.hidden(obs)
        move = torch.clamp(self.gain * h[:, 2, :3], -1, 1)
        at_obj = self._fetching(obs)
        grip = (torch.zeros(move.shape[0], 1) if at_obj is None
                else torch.as_tensor(np.where(at_obj, 1.0, -1.0), dtype=move.dtype)[:, None])  # close at the object
        return torch.cat([move, grip], dim=1).numpy()


def make_toy_policy() -> ToyPolicy:
    return ToyPolicy()


class ToySAE(nn.Module):
    """SAE with a given dictionary ``W_dec`` [m, d]: z = ReLU(W_dec (x - b_dec)) where > threshold."""

    def __init__(self, W_dec: torch.Tensor, *, b_dec: torch.Tensor | None = None, threshold: float = 1e-3, site: str | None = None):
        super().__init__()
        self.W_dec = nn.Parameter(torch.as_tensor(W_dec, dtype=torch.float32), requires_grad=False)
        self.b_dec = nn.Parameter(torch.zeros(self.W_dec.shape[1]) if b_dec is None else torch.as_tensor(b_dec, dtype=torch.float32),
                                  requires_grad=False)
        self.threshold = float(threshold)
        self.d_sae, self.d_in = self.W_dec.shape
        self.metadata = {"site": site} if site else {}

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        pre = (x.to(self.W_dec.dtype) - self.b_dec) @ self.W_dec.T
        return torch.where(pre > self.threshold, pre, torch.zeros_like(pre))

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return z @ self.W_dec + self.b_dec


def signed_basis(d: int) -> torch.Tensor:
    """[2d, d] dictionary: row 2k = +e_k, row 2k+1 = -e_k."""
    eye = torch.eye(d)
    return torch.stack([eye, -eye], dim=1).reshape(2 * d, d)


def toy_sae(site: str = "backbone.blocks.0.hook_resid_post") -> ToySAE:
    """The planted SAE for the toy policy's hidden space at ``site``."""
    return ToySAE(signed_basis(TOY_D), site=site)


__all__ = ["ToyEnv", "ToyObservation", "ToyPolicy", "ToySAE", "make_toy_env", "make_toy_policy", "signed_basis", "toy_sae",
           "TOY_D", "TOY_TASKS", "FETCH_TASKS", "GRASP_RADIUS", "FEATURE_PLUS_X", "FEATURE_PLUS_Y",
           "TOY_SITE", "toy_engine", "toy_factories", "toy_kit", "record_toy_run"]


TOY_SITE = "backbone.blocks.0.hook_resid_post"


def toy_engine(n_seeds: int = 12, tasks=("reach-right",), batch_size: int = 6, **kw):
    """An EngineConfig for the toy world (seeds 100, 101, ...)."""
    from eventsae.experiments.engine.trials import EngineConfig

    return EngineConfig(env="toy", policy="toy", saes={TOY_SITE: "toy-signed-basis"}, tasks=list(tasks),
                        seeds=list(range(100, 100 + n_seeds)), batch_size=batch_size, **kw)


def toy_factories(step_delay: float = 0.0) -> dict:
    """Picklable env/policy/SAE factories of the toy world (``run_trials(**toy_factories())``)."""
    import functools

    env = functools.partial(make_toy_env, step_delay=step_delay) if step_delay else make_toy_env
    return {"env_factory": env, "policy_factory": make_toy_policy, "sae_factory": toy_sae}


def toy_kit():
    """The toy world's own policy and SAE (its row in :mod:`eventsae.envs.worlds`): ``evaluate --world toy``."""
    from eventsae.envs.worlds import WorldKit

    return WorldKit(factories=toy_factories(), policy="toy", sae="toy-signed-basis", tasks=["reach-right"])


def record_toy_run(run, tasks=("reach-right", "reach-up"), n_eps: int = 8, max_steps: int = 12, seed0: int = 0,
                   sites=(TOY_SITE,)) -> None:
    """Record toy rollouts into ``<run>/rollouts`` (episode tables, frames, states) and ``<run>/activations/<site>``
    (three tokens a step: state, text, action), as ``eventsae record`` lays them out; an episode ends at its success.
    For experiments that read a run's recorded activations (the cross-task injection) on the toy world."""
    from pathlib import Path

    from eventsae import rundir
    from eventsae.rollouts import RolloutWriter
    from eventsae.sites import capture
    from eventsae.store import ActivationWriter

    run = Path(run)
    lay = RunLayout(run)
    img = 8
    rundir.prepare_stage(lay.rollouts, {"policy": "toy", "policy_name": "toy", "suite": "toy", "tasks": list(tasks),
                                        "image_size": img, "world": "toy"})
    writer = RolloutWriter(lay.rollouts, frame_shape=(img, img, 3), state_dim=3)
    acts = {s: ActivationWriter(lay.activations(s), site=s, dim=TOY_D, dtype="float32", extra_meta={"policy": "toy"})
            for s in sites}
    kinds = ToyPolicy.TOKEN_KINDS
    ep = 0
    for task in tasks:
        env, pol = ToyEnv(task, n_eps, max_steps=max_steps, image_size=img), ToyPolicy()
        seeds = list(range(seed0, seed0 + n_eps))
        per_step: dict[str, list] = {s: [] for s in sites}

        def sink(site, hidden, info, _buf=per_step):
            _buf[site].append(hidden.numpy().copy())

        obs = env.reset([0] * n_eps, seeds)
        pol.reset(n_eps)
        hist: dict[str, list] = {k: [] for k in ("ee", "obj", "goal", "act", "succ")}
        with capture(pol, list(sites), sink):
            for _ in range(max_steps):
                a = pol.act(obs)
                for k, v in (("ee", obs.ee_pos), ("obj", obs.obj_pos), ("goal", obs.goal_pos), ("act", a)):
                    hist[k].append(np.array(v, copy=True))
                obs = env.step(a)
                hist["succ"].append(obs.success.copy())
        H = {k: np.stack(v) for k, v in hist.items()}  # [T, B, ...]
        for i in range(n_eps):
            done = np.flatnonzero(H["succ"][:, i])
            T = int(done[0]) + 1 if done.size else max_steps
            steps = {"episode": np.full(T, ep, np.int32), "task": [task] * T, "instruction": [obs.instruction[i]] * T,
                     "variation": np.zeros(T, np.int64), "seed": np.full(T, seeds[i], np.int64),
                     "t": np.arange(T, dtype=np.int32), "gripper": np.ones(T, np.float32),
                     "gripper_action": H["act"][:T, i, 3], "action": H["act"][:T, i], "success": H["succ"][:T, i],
                     **{f"{k}_{c}": H[k][:T, i, j] for k in ("ee", "obj", "goal") for j, c in enumerate("xyz")}}
            writer.write_episode(ep, steps, np.zeros((T, img, img, 3), np.uint8), H["ee"][:T, i].astype(np.float64))
            st = np.repeat(np.arange(T), 3)
            for s in sites:
                x = np.concatenate([per_step[s][t][i] for t in range(T)])
                acts[s].write_episode(ep, x, {"step": st, "call": np.zeros_like(st), "denoise_step": np.full_like(st, -1),
                                              "token_pos": np.tile(np.arange(3), T), "token_kind": np.tile(kinds, T),
                                              "action_offset": np.full_like(st, -1), "aligned_step": st,
                                              "predicts_action": np.tile((kinds == "action").astype(np.int8), T)})
            ep += 1
    rundir.mark_complete(lay.rollouts, {"episodes": ep})

"""The policy base class, the policy registry and checkpoint files.

A policy kind is registered with its config class::

    @register_policy("token", config=TokenVLAConfig)
    class TokenVLA(Policy):
        streams = ("backbone",)
        ...

and a checkpoint is a folder::

    config.json        {"policy": <the kind's config>, "train": TrainConfig | null,
                        "state_scaler": ..., "instructions": [...]}
    tokenizer.json     the instruction tokenizer (``tokenizers``)
    model.safetensors  weights
    metrics.json       measured success rates (written by ``eventsae policy eval``)

:func:`load_policy` builds the class registered for ``config.json``'s ``policy.kind``.

The same registry holds the adapter families (:data:`FAMILIES`, :func:`register_family`): a ``--policy`` value
``<family>:<target>`` opens ``load(target)`` of its family (a real VLA's adapter, ``openvla:<folder>``), which only
has to satisfy :class:`eventsae.protocols.PolicyLike` (:mod:`eventsae.policies.resolve`).
This module imports no policy: the built-ins register themselves when
:mod:`eventsae.policies` is imported (which importing this module always does first).
"""

from __future__ import annotations

import json
from abc import ABC, abstractmethod
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING, Callable, ClassVar, Mapping, Sequence, TypeVar

import numpy as np
import torch
from pydantic import BaseModel, Field
from safetensors.torch import load_file, save_file
from tokenizers import Tokenizer
from torch import nn

from eventsae.io import atomic_write_bytes, atomic_write_json
from eventsae.policies.builtin.common import StateScaler
from eventsae.refs import Ref
from eventsae.sites import STREAM_NAME, ForwardInfo, Site, SiteError, check_site

if TYPE_CHECKING:
    from eventsae.policies.builtin.common import ImitationBatch
    from eventsae.policies.builtin.train import TrainConfig

ASSETS = Path(__file__).resolve().parent.parent / "assets" / "policies"
STATE_INPUTS = {"proprio": 4, "obj_pos": 3, "goal_pos": 3}


class PolicyConfig(BaseModel):
    """Architecture fields every built-in VLA shares; each kind's config subclasses it and fixes ``kind``."""

    kind: str
    name: str = ""
    suite: str = "default"
    image_size: int = 64
    d_model: int = 128
    n_layers: int = 4
    n_heads: int = 4
    n_kv_heads: int = 4
    head_dim: int = 32
    d_ff: int = 256
    text_len: int = 12
    action_dim: int = 4
    action_bins: int = 256
    state_bins: int = 256
    state_inputs: list[str] = Field(default_factory=lambda: ["proprio", "goal_pos"])

    @property
    def state_dim(self) -> int:
        return sum(STATE_INPUTS[k] for k in self.state_inputs)

    @property
    def action_chunk_len(self) -> int:
        """Consecutive demonstration actions one training example needs (1: a single action)."""
        return 1


class PolicyError(RuntimeError):
    """A policy or checkpoint cannot be used as asked."""


def state_vector(obs, inputs: list[str]) -> np.ndarray:
    """Concatenate the observation fields named in ``inputs`` -> float32 [B, state_dim]."""
    parts = []
    for key in inputs:
        if key not in STATE_INPUTS:
            raise PolicyError(f"unknown state input {key!r}; valid: {sorted(STATE_INPUTS)}")
        parts.append(np.asarray(getattr(obs, key), np.float32).reshape(len(obs.instruction), -1))
    return np.concatenate(parts, axis=1)


class Policy(nn.Module, ABC):
    """Base of the built-in VLAs (it satisfies :class:`eventsae.protocols.PolicyLike`).

    ``act(obs, slots)`` maps an Observation batch (B rows) to actions float32 [B, action_dim];
    ``slots`` says which environment slot each row is (default 0..B-1) so per-episode
    state (action queues, noise generators) survives batches whose rows change.

    A concrete subclass declares ``streams`` (its hookable streams, e.g. ``("backbone",)``)
    and implements the abstract methods; both are checked when the class is created. Pass
    ``abstract=True`` in the class statement for an intermediate base class. The
    :func:`register_policy` decorator sets ``kind`` and ``config_class``.
    """

    kind: ClassVar[str] = ""
    config_class: ClassVar[type[PolicyConfig]] = PolicyConfig
    streams: ClassVar[tuple[str, ...]] = ()

    def __init_subclass__(cls, abstract: bool = False, **kwargs):
        super().__init_subclass__(**kwargs)
        if abstract:
            return
        streams = cls.streams
        if not isinstance(streams, tuple) or not streams or not all(isinstance(s, str) and STREAM_NAME.match(s)
                                                                    for s in streams):
            raise TypeError(f"policy class {cls.__name__} must declare streams as a non-empty tuple of lower-case "
                            f"names, e.g. streams = ('backbone',); got {streams!r}")
        missing = sorted(name for name in Policy.__abstractmethods__
                         if getattr(getattr(cls, name, None), "__isabstractmethod__", False))
        if missing:
            raise TypeError(f"policy class {cls.__name__} does not implement {', '.join(missing)} "
                            "(pass abstract=True in the class statement for a base class)")

    def __init__(self, config: PolicyConfig, tokenizer: Tokenizer, scaler: StateScaler, instructions: list[str]):
        super().__init__()
        self.config = config
        self.tokenizer = tokenizer
        self.scaler = scaler
        self.instructions = list(instructions)
        self._info: dict[str, ForwardInfo] = {}

    # --- declared members (eventsae.protocols.PolicyLike) ---
    @property
    def name(self) -> str:
        """The config's ``name`` (``""`` for an unnamed policy)."""
        return self.config.name

    @property
    def action_dim(self) -> int:
        return self.config.action_dim

    @property
    def action_horizon(self) -> int:
        """Actions executed open-loop per sampled chunk: 1 (a kind that samples chunks overrides it)."""
        return 1

    # --- hook-site protocol (eventsae.protocols.HookedPolicy) ---
    @abstractmethod
    def layer_paths(self, stream: str) -> str:
        """Dotted path of the module list holding ``stream``'s blocks."""

    def n_layers(self, stream: str) -> int:
        return self.config.n_layers

    @abstractmethod
    def stream_dim(self, stream: str) -> int:
        """Width d of ``stream``'s hidden states."""

    def sites(self) -> list[str]:
        return [f"{s}.blocks.{layer}.{hook}" for s in self.streams for layer in range(self.n_layers(s))
                for hook in ("hook_resid_post", "hook_mlp_out")]

    def site_module_path(self, site: str) -> str:
        parsed = check_site(self, site)
        path = f"{self.layer_paths(parsed.stream)}.{parsed.layer}"
        return path + (".mlp" if parsed.hook == "hook_mlp_out" else "")

    def site_dim(self, site: str) -> int:
        return self.stream_dim(Site.parse(site).stream)

    def root_module(self) -> nn.Module:
        return self

    def forward_info(self, stream: str) -> ForwardInfo:
        if stream not in self._info:
            raise SiteError(f"no forward pass of stream {stream!r} is running")
        return self._info[stream]

    # --- acting ---
    def reset(self, n: int, seeds: Sequence[int] | None = None) -> None:
        """Start new episodes in ``n`` slots (seeds make stochastic decoding reproducible)."""

    @abstractmethod
    def act(self, obs, slots: np.ndarray | None = None) -> np.ndarray:
        """Actions float32 [B, action_dim] for the B rows of ``obs``."""

    def state_tensor(self, obs) -> torch.Tensor:
        return torch.from_numpy(self.scaler(state_vector(obs, self.config.state_inputs)))

    # --- training (eventsae.policies.builtin.train) ---
    @abstractmethod
    def imitation_loss(self, batch: ImitationBatch, train: TrainConfig, generator: torch.Generator) -> torch.Tensor:
        """Scalar behaviour-cloning loss of one batch of demonstration steps."""

    # --- files ---
    def save(self, folder: Path, train_config: dict | None = None) -> None:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write_json(folder / "config.json", {
            "policy": self.config.model_dump(), "train": train_config,
            "state_scaler": self.scaler.to_dict(), "instructions": self.instructions,
        })
        atomic_write_bytes(folder / "tokenizer.json", self.tokenizer.to_str().encode())
        tensors = {k: v.detach().contiguous().clone() for k, v in self.state_dict().items()}
        tmp = folder / ".model.safetensors.tmp"
        save_file(tensors, str(tmp))
        tmp.replace(folder / "model.safetensors")


# --- the registry ---

_REGISTRY: dict[str, type[Policy]] = {}
PolicyClass = TypeVar("PolicyClass", bound=type[Policy])


def register_policy(kind: str, *, config: type[PolicyConfig]) -> Callable[[PolicyClass], PolicyClass]:
    """Class decorator: register a :class:`Policy` subclass as ``kind``, configured by ``config``.

    ``config`` subclasses :class:`PolicyConfig` with ``kind`` defaulting to ``kind`` (so a
    saved config.json names it). Registering another class under a taken kind is an error.
    """
    if not (isinstance(config, type) and issubclass(config, PolicyConfig)):
        raise TypeError(f"register_policy({kind!r}): config must be a PolicyConfig subclass, got {config!r}")
    default_kind = config.model_fields["kind"].default
    if default_kind != kind:
        raise TypeError(f"register_policy({kind!r}): {config.__name__}.kind must default to {kind!r}, "
                        f"got {default_kind!r}")

    def decorate(cls: PolicyClass) -> PolicyClass:
        if not (isinstance(cls, type) and issubclass(cls, Policy)):
            raise TypeError(f"register_policy({kind!r}) decorates Policy subclasses, not {cls!r}")
        taken = _REGISTRY.get(kind)
        if taken is not None and (taken.__module__, taken.__qualname__) != (cls.__module__, cls.__qualname__):
            raise PolicyError(f"policy kind {kind!r} is already registered to {taken.__module__}.{taken.__qualname__}")
        cls.kind = kind
        cls.config_class = config
        _REGISTRY[kind] = cls
        return cls

    return decorate


LAZY_KINDS = {"planted-flow": "eventsae.policies.planted"}
"""Kinds whose module registers them on first use (a saved checkpoint of that kind imports it)."""


# --- adapter families: ``--policy <family>:<target>`` opens a policy that is no checkpoint of a kind above ---

_FAMILIES: dict[str, Ref] = {"openvla": "eventsae.policies.openvla:load", "lerobot": "eventsae.policies.lerobot:load",
                             "planted": "eventsae.policies.planted:load"}
FAMILIES: Mapping[str, Ref] = MappingProxyType(_FAMILIES)
"""Policy family prefix -> its ``load(target) -> PolicyLike`` (a function or its ``"module:name"``, imported when
the prefix is first used): a live read-only view of the families :func:`register_family` adds."""


def register_family(prefix: str, load: Ref) -> None:
    """Let ``--policy <prefix>:<target>`` open ``load(target)`` in every stage (record, sites, evaluate, serve)."""
    if not prefix.isidentifier():
        raise PolicyError(f"policy family {prefix!r}: an identifier (it is the text before ':' in --policy)")
    if prefix in _FAMILIES and _FAMILIES[prefix] != load:
        raise PolicyError(f"policy family {prefix!r} is registered already")
    _FAMILIES[prefix] = load


def unregister_family(prefix: str) -> None:
    """Take a family :func:`register_family` added off again (a plugin's or a test's own)."""
    _FAMILIES.pop(prefix, None)


def registered_kinds() -> list[str]:
    return sorted(_REGISTRY)


def policy_class(kind: str) -> type[Policy]:
    """The class registered for ``kind``; PolicyError naming the registered kinds otherwise."""
    if kind not in _REGISTRY and kind in LAZY_KINDS:
        import importlib

        importlib.import_module(LAZY_KINDS[kind])
    if kind not in _REGISTRY:
        raise PolicyError(f"unknown policy kind {kind!r}; registered kinds: {', '.join(registered_kinds())} (a policy "
                          "of another kind registers itself with @register_policy when its module is imported)")
    return _REGISTRY[kind]


def policy_config(data: dict | PolicyConfig) -> PolicyConfig:
    """Validate a policy config (a dict with ``kind``, e.g. config.json's ``policy``) with its kind's config class."""
    if isinstance(data, PolicyConfig):
        data = data.model_dump()
    if not isinstance(data, dict) or "kind" not in data:
        raise PolicyError(f"a policy config needs a 'kind' ({', '.join(registered_kinds())}); got {data!r}")
    return policy_class(data["kind"]).config_class(**data)


def build_policy(config: PolicyConfig, tokenizer: Tokenizer, scaler: StateScaler, instructions: list[str]) -> Policy:
    """A freshly initialised policy of ``config.kind``."""
    cls = policy_class(config.kind)
    if not isinstance(config, cls.config_class):
        raise PolicyError(f"a {config.kind!r} policy needs a {cls.config_class.__name__}, got a "
                          f"{type(config).__name__} (build it with policy_config)")
    return cls(config, tokenizer, scaler, instructions)


# --- checkpoint folders ---

def builtin_policy_names() -> list[str]:
    if not ASSETS.exists():
        return []
    return sorted(p.name for p in ASSETS.iterdir() if (p / "model.safetensors").exists())


def resolve_policy_path(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if (p / "config.json").exists():
        return p
    if (ASSETS / str(name_or_path) / "config.json").exists():
        return ASSETS / str(name_or_path)
    raise PolicyError(
        f"unknown policy {str(name_or_path)!r}: not a checkpoint folder and not a built-in policy "
        f"(built-in: {', '.join(builtin_policy_names()) or 'none'})"
    )


def load_policy(name_or_path: str | Path) -> Policy:
    """Load a built-in policy by name (``token-vla``, ``flow-vla``) or a checkpoint folder of a registered kind."""
    folder = resolve_policy_path(name_or_path)
    try:
        meta = json.loads((folder / "config.json").read_text())
        config = policy_config(meta["policy"])
        tokenizer = Tokenizer.from_file(str(folder / "tokenizer.json"))
        scaler = StateScaler.from_dict(meta["state_scaler"])
    except PolicyError as exc:
        raise PolicyError(f"{folder}: {exc}") from exc
    except (OSError, KeyError, ValueError) as exc:
        raise PolicyError(f"{folder}: unreadable policy checkpoint config ({exc})") from exc
    policy = build_policy(config, tokenizer, scaler, meta.get("instructions", []))
    try:
        state = load_file(str(folder / "model.safetensors"))
    except Exception as exc:  # safetensors raises its own error types
        raise PolicyError(f"{folder}/model.safetensors cannot be read ({exc})") from exc
    _check_weights(folder, policy.state_dict(), state)
    policy.load_state_dict(state)
    policy.eval()
    return policy


def _check_weights(folder: Path, expected: dict[str, torch.Tensor], state: dict[str, torch.Tensor]) -> None:
    """PolicyError naming missing, unexpected and mis-shaped tensors of a checkpoint."""
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    wrong = sorted(k for k in set(expected) & set(state) if tuple(expected[k].shape) != tuple(state[k].shape))
    if missing or unexpected or wrong:
        shapes = [(k, tuple(state[k].shape), tuple(expected[k].shape)) for k in wrong[:5]]
        detail = "; ".join(filter(None, [
            f"missing {missing[:5]}" if missing else "", f"unexpected {unexpected[:5]}" if unexpected else "",
            f"shape mismatch {shapes}" if wrong else "",
        ]))
        raise PolicyError(f"{folder}: weights do not match config.json ({detail})")

"""Hook sites: stable names, capture and patch context managers.

A site is named ``<stream>.blocks.<L>.<hook>``: a stream the policy declares
(``Policy.streams``, e.g. ``backbone`` and ``expert``); hook ``hook_resid_post`` (the
block's output, after the residual addition) or ``hook_mlp_out`` (the MLP's output,
before it is added back). Each policy maps site names to module paths
(:meth:`eventsae.protocols.HookedPolicy.site_module_path`).

Before running a stream's forward pass, a policy publishes a :class:`ForwardInfo`
describing the tokens of that pass (token kinds, action offsets, env step, call and
denoising step). Capture hooks attach it to every hidden state they record; patch
hooks pass it to the intervention so it can edit one token kind only.

Hidden states seen by hooks are always (B, S, d): B batch rows (environments), S
tokens of that forward call.
"""

from __future__ import annotations

import contextlib
import re
from dataclasses import dataclass, field
from typing import Callable, Iterator, Sequence

import numpy as np
import torch

from eventsae.protocols import DeclaredStreams, HookedPolicy, policy_name, supports

HOOKS = ("hook_resid_post", "hook_mlp_out")
_STREAM = r"[a-z][a-z0-9_]*"
STREAM_NAME = re.compile(rf"^{_STREAM}$")  # what a policy may declare as a stream
_SITE_RE = re.compile(rf"^({_STREAM})\.blocks\.(\d+)\.(hook_resid_post|hook_mlp_out)$")


class SiteError(ValueError):
    """An unknown, malformed or unreachable hook site."""


@dataclass(frozen=True)
class Site:
    stream: str
    layer: int
    hook: str

    @property
    def name(self) -> str:
        return f"{self.stream}.blocks.{self.layer}.{self.hook}"

    @classmethod
    def parse(cls, name: str) -> "Site":
        m = _SITE_RE.match(name)
        if not m:
            raise SiteError(
                f"malformed site name {name!r}: expected <stream>.blocks.<L>.<hook> with a lower-case stream "
                f"name (one the policy declares, e.g. backbone) and hook in {HOOKS}"
            )
        return cls(m.group(1), int(m.group(2)), m.group(3))

    def __str__(self) -> str:
        return self.name


@dataclass
class ForwardInfo:
    """What one forward pass of one stream is computing.

    token_kinds: length-S array of "image" | "text" | "state" | "action" | "pad" (a padding position).
    action_offsets: length-S int array, offset j in the action chunk or -1.
    batch_slots: length-B int array, which environment slot each batch row is.
    predicts_action: length-S bool array, whether a token's output predicts an action (the
      position whose next token is an action token, the prefix's last one included; an
      action-expert token); None when the policy does not say.
    row_steps: length-B int array, each row's env step when the rows are at different steps
      (:attr:`eventsae.envs.base.Observation.steps`); None: every row is at ``step``.
    """

    stream: str
    step: int
    call: int
    token_kinds: np.ndarray
    action_offsets: np.ndarray
    batch_slots: np.ndarray
    denoise_step: int = -1
    token_positions: np.ndarray | None = None
    predicts_action: np.ndarray | None = None
    row_steps: np.ndarray | None = None

    def step_of_row(self, row: int) -> int:
        """The env step of batch row ``row``."""
        return self.step if self.row_steps is None else int(self.row_steps[row])

    def positions(self) -> np.ndarray:
        if self.token_positions is not None:
            return self.token_positions
        return np.arange(len(self.token_kinds))

    def kind_mask(self, kind: str | None) -> np.ndarray:
        """Boolean (S,) mask of the tokens of a token set: a kind, ``predicts_action``, or all (None)."""
        if kind is None:
            return np.ones(len(self.token_kinds), dtype=bool)
        if kind == "predicts_action":
            if self.predicts_action is None:
                raise SiteError(f"stream {self.stream!r}: the policy does not publish which tokens predict actions "
                                "(ForwardInfo.predicts_action), so the token set 'predicts_action' cannot be selected")
            return np.asarray(self.predicts_action, dtype=bool)
        return np.asarray(self.token_kinds) == kind


def row_steps(obs) -> np.ndarray | None:
    """An observation's per-row steps (int64 [B]) when its rows are at different steps, else None."""
    steps = getattr(obs, "steps", None)
    return None if steps is None else np.asarray(steps, dtype=np.int64)


def declared_streams(policy: HookedPolicy) -> tuple[str, ...]:
    """The streams a policy declares (``policy.streams``), else the streams its site names use, in order."""
    streams = policy.streams if supports(policy, DeclaredStreams) else None
    if streams:
        return tuple(streams)
    return tuple(dict.fromkeys(Site.parse(s).stream for s in policy.sites()))


def check_site(policy: HookedPolicy, site: str) -> Site:
    """The parsed site; SiteError naming the declared streams or the valid sites if the policy lacks it."""
    parsed = Site.parse(site)
    valid = policy.sites()
    streams = declared_streams(policy)
    name = policy_name(policy)
    if parsed.stream not in streams:
        raise SiteError(f"policy {name} has no stream {parsed.stream!r} (site {site!r}); declared streams: "
                        f"{', '.join(streams)}; valid sites: {', '.join(valid)}")
    if site not in valid:
        raise SiteError(f"policy {name} has no site {site!r}; valid sites: {', '.join(valid)}")
    return parsed


def resolve_site(policy: HookedPolicy, site: str) -> tuple[Site, torch.nn.Module]:
    """The parsed site and the module it hooks; SiteError naming the valid streams and sites if absent."""
    parsed = check_site(policy, site)
    path = policy.site_module_path(site)
    try:
        module = policy.root_module().get_submodule(path)
    except AttributeError as exc:
        raise SiteError(f"site {site!r} maps to module {path!r}, which the policy does not have") from exc
    return parsed, module


def _hidden_of(output):
    """The hidden-state tensor inside a module output (tensor, or tuple whose first item it is)."""
    if isinstance(output, torch.Tensor):
        return output
    if isinstance(output, (tuple, list)) and output and isinstance(output[0], torch.Tensor):
        return output[0]
    raise SiteError(f"cannot find a hidden-state tensor in module output of type {type(output).__name__}")


def _replace_hidden(output, new: torch.Tensor):
    if isinstance(output, torch.Tensor):
        return new
    return type(output)((new, *output[1:])) if isinstance(output, tuple) else [new, *output[1:]]


CaptureSink = Callable[[str, torch.Tensor, ForwardInfo], None]


@contextlib.contextmanager
def capture(policy: HookedPolicy, sites: Sequence[str], sink: CaptureSink) -> Iterator[None]:
    """Call ``sink(site, hidden (B,S,d) detached, info)`` each time a site fires.

    Hooks are removed on exit, whatever happens inside the block.
    """
    handles = []
    try:
        for name in sites:
            parsed, module = resolve_site(policy, name)

            def hook(_mod, _inp, output, _name=name, _stream=parsed.stream):
                sink(_name, _hidden_of(output).detach(), policy.forward_info(_stream))

            handles.append(module.register_forward_hook(hook))
        yield
    finally:
        for h in handles:
            h.remove()


Intervention = Callable[[torch.Tensor, ForwardInfo], torch.Tensor]


@contextlib.contextmanager
def patch(policy: HookedPolicy, site: str, intervention: Intervention) -> Iterator[None]:
    """Replace a site's hidden state by ``intervention(hidden (B,S,d), info)``.

    The hook is removed on exit, whatever happens inside the block.
    """
    parsed, module = resolve_site(policy, site)

    def hook(_mod, _inp, output):
        hidden = _hidden_of(output)
        new = intervention(hidden, policy.forward_info(parsed.stream))
        if new.shape != hidden.shape:
            raise SiteError(f"intervention at {site} returned shape {tuple(new.shape)}, expected {tuple(hidden.shape)}")
        return _replace_hidden(output, new.to(hidden.dtype))

    handle = module.register_forward_hook(hook)
    try:
        yield
    finally:
        handle.remove()


@dataclass
class FiredSite:
    site: str
    shape: tuple[int, ...]
    call: int
    denoise_step: int


@dataclass
class SiteRecorder:
    """A sink that remembers the order and shapes of fired sites (for contract tests)."""

    fired: list[FiredSite] = field(default_factory=list)

    def __call__(self, site: str, hidden: torch.Tensor, info: ForwardInfo) -> None:
        self.fired.append(FiredSite(site, tuple(hidden.shape), info.call, info.denoise_step))

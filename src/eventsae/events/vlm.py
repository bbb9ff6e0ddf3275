"""Cluster labels from a vision-language model behind any OpenAI-compatible chat endpoint.

Works with vLLM, Ollama, llama.cpp's server and hosted APIs: ``POST {base_url}/chat/completions``
with the paper's prompt (Appendix C) filled per cluster and the exemplar strips' frames as
base64 PNG data URLs. The reply must be exactly one JSON object with exactly the keys
``phrase`` (a non-empty string) and ``phase`` (one of PHASES); anything else is retried a
bounded number of times and then reported as failed, never guessed or repaired. Rate
limits (429), server errors (5xx), timeouts and dropped connections are retried with
exponential backoff (honouring Retry-After, capped). Valid replies are cached on disk by a
hash of the model, the prompt and the images, so a re-run asks only for what is missing.

The client uses ``httpx`` directly: the protocol is one POST, and a plain client keeps
retries, timeouts and errors under this module's control (no ``openai`` package needed).
"""

from __future__ import annotations

import base64
import hashlib
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

log = logging.getLogger(__name__)

PHASES = ("pre_grasp", "immobilization", "contact", "detach", "post_grasp", "transition")

PROMPT_TEMPLATE = """You are labeling a recurring event in a robot manipulation task.

You will be shown {n_clips} image sequences from different rollout
episodes of the same task. Each sequence contains {n_frames} images in
chronological order. All sequences were clustered automatically
and are intended to depict the same recurring event type. Treat
each sequence as one short clip; the model input is therefore a
small batch of clips.

Task instruction: "{instruction}"
Cluster id: {cluster_id}
Episode coverage: {coverage}

Your job is to assign one canonical phrase describing the shared
event across the sequences. Focus on the common event across clips,
not small differences between episodes. Prefer a dynamic event
description (e.g., releasing, approaching) over a static state
description. If the later frames make the event clearer, prioritize
them when choosing the phrase and phase.

Choose exactly one phase label from the closed set:
  pre_grasp, immobilization, contact, detach, post_grasp,
  transition.

Return JSON with exactly two keys:
  {{
    "phrase": <short canonical event phrase>,
    "phase":  <one label from the set above>
  }}

The top-level JSON value must be a single object, not a list.
Output exactly one short human-readable phrase. Do not include
any keys other than "phrase" and "phase", and do not include
markdown fences."""


def build_prompt(instruction: str, cluster_id: str, coverage: float, n_clips: int, n_frames: int) -> str:
    """The Appendix C prompt filled for one cluster (coverage as a fraction, two decimals)."""
    return PROMPT_TEMPLATE.format(instruction=instruction, cluster_id=cluster_id, coverage=f"{coverage:.2f}",
                                  n_clips=n_clips, n_frames=n_frames)


class ReplyError(ValueError):
    """The model answered, but not with exactly one valid {phrase, phase} object."""


class TransientError(RuntimeError):
    """Rate limit, server error, timeout or dropped connection: worth retrying."""

    def __init__(self, msg: str, retry_after: float | None = None, connection: bool = False):
        super().__init__(msg)
        self.retry_after = retry_after
        self.connection = connection


class FatalError(RuntimeError):
    """A request the endpoint refuses (bad request, auth, unknown model): retrying won't help."""


def parse_reply(text: str) -> dict[str, str]:
    """Validate a reply: one JSON object with exactly ``phrase`` (non-empty str) and ``phase`` (in PHASES)."""
    try:
        obj = json.loads(text.strip())
    except (json.JSONDecodeError, AttributeError) as exc:
        raise ReplyError(f"reply is not a single JSON value ({exc}): {text[:200]!r}") from exc
    if not isinstance(obj, dict):
        raise ReplyError(f"reply is a JSON {type(obj).__name__}, not an object: {text[:200]!r}")
    if set(obj) != {"phrase", "phase"}:
        raise ReplyError(f"reply keys are {sorted(obj)}, expected exactly ['phase', 'phrase']")
    phrase, phase = obj["phrase"], obj["phase"]
    if not isinstance(phrase, str) or not phrase.strip():
        raise ReplyError(f"phrase must be a non-empty string, got {phrase!r}")
    if phase not in PHASES:
        raise ReplyError(f"phase {phase!r} is not one of {', '.join(PHASES)}")
    return {"phrase": phrase.strip(), "phase": phase}


def png_data_url(image: np.ndarray) -> str:
    from eventsae.events.bundles import encode_png

    return "data:image/png;base64," + base64.b64encode(encode_png(image)).decode("ascii")


def build_messages(prompt: str, clips: Sequence[Sequence[np.ndarray]]) -> list[dict[str, Any]]:
    """One user message: the prompt, then per clip a "Sequence k" marker and its frames as images."""
    content: list[dict[str, Any]] = [{"type": "text", "text": prompt}]
    for k, clip in enumerate(clips, start=1):
        content.append({"type": "text", "text": f"Sequence {k}:"})
        for frame in clip:
            content.append({"type": "image_url", "image_url": {"url": png_data_url(frame)}})
    return [{"role": "user", "content": content}]


def cache_key(model: str, messages: list[dict[str, Any]]) -> str:
    """sha256 of the model and the full request content (prompt text and image bytes)."""
    h = hashlib.sha256()
    h.update(model.encode())
    h.update(json.dumps(messages, sort_keys=True).encode())
    return h.hexdigest()


@dataclass
class ChatClient:
    """Minimal OpenAI-compatible chat-completions client (one request per ``complete``)."""

    base_url: str
    model: str
    api_key: str | None = None
    timeout_s: float = 60.0
    temperature: float = 0.0
    max_tokens: int = 200
    extra_body: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        import httpx

        headers = {"Content-Type": "application/json"}
        if self.api_key:
            headers["Authorization"] = f"Bearer {self.api_key}"
        self._http = httpx.Client(base_url=self.base_url.rstrip("/"), headers=headers, timeout=self.timeout_s, trust_env=False)

    def close(self) -> None:
        self._http.close()

    def complete(self, messages: list[dict[str, Any]]) -> str:
        """POST one chat completion; returns the first choice's message content."""
        import httpx

        body = {"model": self.model, "messages": messages, "temperature": self.temperature, "max_tokens": self.max_tokens,
                **self.extra_body}
        url = "/chat/completions"
        try:
            r = self._http.post(url, json=body)
        except httpx.TimeoutException as exc:
            raise TransientError(f"timed out after {self.timeout_s:g} s ({type(exc).__name__})") from exc
        except (httpx.ConnectError, httpx.RemoteProtocolError, httpx.ReadError, httpx.WriteError) as exc:
            raise TransientError(f"cannot reach {self.base_url} ({type(exc).__name__}: {exc})", connection=True) from exc
        if r.status_code == 429 or r.status_code >= 500:
            ra = r.headers.get("retry-after")
            try:
                retry_after = float(ra) if ra is not None else None
            except ValueError:
                retry_after = None
            raise TransientError(f"HTTP {r.status_code}: {r.text[:200]}", retry_after=retry_after)
        if r.status_code >= 400:
            raise FatalError(f"HTTP {r.status_code} from {self.base_url}{url}: {r.text[:300]}")
        try:
            data = r.json()
            content = data["choices"][0]["message"]["content"]
        except (ValueError, KeyError, IndexError, TypeError) as exc:
            raise ReplyError(f"response is not a chat completion ({exc}): {r.text[:200]!r}") from exc
        if isinstance(content, list):  # some servers return content parts
            content = "".join(p.get("text", "") for p in content if isinstance(p, dict))
        if not isinstance(content, str):
            raise ReplyError(f"message content is {type(content).__name__}, not text")
        return content


@dataclass
class LabelResult:
    label: dict[str, str] | None
    attempts: int
    errors: list[str]
    cached: bool = False
    connection_only: bool = False  # every attempt failed to reach the endpoint


def request_label(
    client: ChatClient, messages: list[dict[str, Any]], *, max_attempts: int = 3, backoff_s: float = 1.0,
    max_backoff_s: float = 30.0, cache_dir: Path | None = None, sleep=time.sleep,
) -> LabelResult:
    """Ask for one cluster's label with bounded retries; a cached valid reply is reused."""
    key = cache_key(client.model, messages)
    cpath = Path(cache_dir) / f"{key}.json" if cache_dir is not None else None
    if cpath is not None and cpath.exists():
        try:
            cached = json.loads(cpath.read_text())
            return LabelResult(parse_reply(cached["reply"]), 0, [], cached=True)
        except (ValueError, KeyError, ReplyError):
            log.warning("vlm: ignoring unreadable cache entry %s", cpath)
    errors: list[str] = []
    connection_only = True
    for attempt in range(1, max_attempts + 1):
        try:
            text = client.complete(messages)
            label = parse_reply(text)
        except ReplyError as exc:
            errors.append(f"attempt {attempt}: invalid reply: {exc}")
            connection_only = False
            continue
        except TransientError as exc:
            errors.append(f"attempt {attempt}: {exc}")
            connection_only &= exc.connection
            if attempt < max_attempts:
                wait = exc.retry_after if exc.retry_after is not None else backoff_s * 2 ** (attempt - 1)
                sleep(min(max(wait, 0.0), max_backoff_s))
            continue
        except FatalError as exc:
            errors.append(f"attempt {attempt}: {exc}")
            return LabelResult(None, attempt, errors)
        if cpath is not None:
            from eventsae.io import atomic_write_json

            atomic_write_json(cpath, {"model": client.model, "reply": text, "label": label})
        return LabelResult(label, attempt, errors)
    return LabelResult(None, max_attempts, errors, connection_only=connection_only)

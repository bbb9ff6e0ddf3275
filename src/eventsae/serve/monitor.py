"""The failure monitor of ``eventsae serve --monitor <run>/monitor/<site>``: a score per request from the SAE codes.

The monitor (``eventsae monitor train``, :mod:`eventsae.monitor`) is a logistic regression on one step's SAE code at
its site, aggregated over tokens as its codes were (``kind_mean:<set>``: the mean code of that token set's
tokens; ``mean``: of all tokens; ``last``: the last token of the last firing; ``denoise=last`` keeps only the
final denoising step's firings). While a request's live chunk is computed (the edited forward while an edit is on,
the unedited one otherwise and in shadow mode), a hook at the site encodes the hidden state of each row's selected
tokens with the served SAE of that site and averages them; the probe's log-odds of failure is the request's score, and the
monitor fires when it is above the threshold calibrated to the stated false-alarm rate. Codes recorded with the
``aligned`` alignment (an action expert's rows counted at the steps they predict) are then read at the step of the
forward instead; for policies without an action expert both are the same.

The SAE is the one the server loaded for that site (``--sae``), which must be the one the monitor was trained on
(its fingerprint is in ``monitor.json``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from eventsae import devices
from eventsae.monitor.probe import LinearProbe
from eventsae.protocols import SAELike
from eventsae.sites import ForwardInfo

MONITOR_ACTIONS = ("log", "hold", "edit-off")


class MonitorError(ValueError):
    """A monitor folder the server cannot serve (names the file and what is wrong)."""


@dataclass
class MonitorTap:
    """A capture sink summing, per batch row, the SAE codes of the monitor's tokens over the forward's firings."""

    monitor: ServedMonitor
    sums: dict[tuple[int, int], torch.Tensor] = field(default_factory=dict)  # (row, denoise step) -> code sum
    counts: dict[tuple[int, int], int] = field(default_factory=dict)

    def __call__(self, _site: str, hidden: torch.Tensor, info: ForwardInfo) -> None:
        mask = self.monitor.token_mask(info)
        if not mask.any():
            return
        slots = info.batch_slots if info.batch_slots is not None else np.arange(hidden.shape[0])
        with torch.no_grad():  # on the hidden state's device (the policy's), the codes then summed on the host
            where = devices.device_of(hidden)
            sae: Any = self.monitor.sae
            if isinstance(sae, torch.nn.Module):
                sae = devices.module_on(sae, where)
            x = hidden[:, devices.to_device(torch.from_numpy(mask), where)].float()  # [B, S', d]
            z = sae.encode(x.reshape(-1, x.shape[-1])).float().reshape(x.shape[0], x.shape[1], -1).cpu()
        for b, slot in enumerate(slots):
            key = (int(slot), int(info.denoise_step))
            if self.monitor.mode == "last":
                self.sums[key], self.counts[key] = z[b, -1].clone(), 1
                continue
            self.sums[key] = z[b].sum(0) + self.sums[key] if key in self.sums else z[b].sum(0)
            self.counts[key] = self.counts.get(key, 0) + int(z.shape[1])

    def scores(self, rows: int) -> list[float | None]:
        """Each row's log-odds of failure (None for a row no selected token was seen in)."""
        out: list[float | None] = []
        for r in range(rows):
            keys = [k for k in self.sums if k[0] == r]
            if self.monitor.denoise == "last" and keys:
                top = max(k[1] for k in keys)
                keys = [k for k in keys if k[1] == top]
            n = sum(self.counts[k] for k in keys)
            if not n:
                out.append(None)
                continue
            code = torch.stack([self.sums[k] for k in keys]).sum(0).numpy() / n
            score = float(self.monitor.probe.score(code[None])[0])
            out.append(score if math.isfinite(score) else None)
        return out


@dataclass
class ServedMonitor:
    """A trained monitor and the served SAE of its site (:meth:`load`)."""

    site: str
    mode: str  # kind_mean | mean | last
    token_set: str | None
    denoise: str  # all | last
    probe: LinearProbe
    threshold: float
    false_alarm: float
    sae: SAELike
    folder: Path

    @classmethod
    def load(cls, folder: Path, saes: dict[str, SAELike]) -> ServedMonitor:
        from eventsae import rundir
        from eventsae.monitor.stage import MONITOR_FILE, PROBE_FILE
        from eventsae.ranking.codes import AggregationConfig, sae_fingerprint

        folder = Path(folder)
        problem = rundir.completion_problem(folder)
        if problem is not None:
            raise MonitorError(f"{folder} holds no complete monitor ({problem}); make one with `eventsae monitor train`")
        meta = json.loads((folder / MONITOR_FILE).read_text())
        site = str(meta["site"])
        if site not in saes:
            raise MonitorError(f"the monitor {folder} reads the codes of {site!r}: start the server with --sae "
                               f"RUN/sae/{site} (loaded: {', '.join(saes) or 'none'})")
        if sae_fingerprint(saes[site]) != meta["sae_fingerprint"]:
            raise MonitorError(f"the monitor {folder} was trained on another SAE of {site!r} than the --sae loaded")
        agg = AggregationConfig.parse(str(meta["aggregation"]))
        if agg.denoise_step not in ("all", "last"):
            raise MonitorError(f"{folder}: aggregation {meta['aggregation']!r}: a served monitor reads all denoising "
                               "steps or the last")
        probe = LinearProbe.load(folder / PROBE_FILE)
        if len(probe.coef) != int(saes[site].d_sae):
            raise MonitorError(f"{folder / PROBE_FILE}: {len(probe.coef)} weights for an SAE of {saes[site].d_sae} "
                               "features")
        threshold = math.inf if meta["threshold"] is None else float(meta["threshold"])
        return cls(site, agg.mode, agg.token_kind if agg.mode == "kind_mean" else None, str(agg.denoise_step),
                   probe, threshold, float(meta["false_alarm"]), saes[site], folder)

    def token_mask(self, info: ForwardInfo) -> np.ndarray:
        kinds = np.asarray(info.token_kinds)
        if self.token_set is None:
            return np.ones(len(kinds), bool)
        if self.token_set == "predicts_action":
            if info.predicts_action is None:
                return np.zeros(len(kinds), bool)
            return np.asarray(info.predicts_action, bool)
        return kinds == self.token_set

    def tap(self) -> MonitorTap:
        return MonitorTap(self)

    def describe(self) -> dict:
        return {"folder": str(self.folder), "site": self.site, "threshold": self.threshold,
                "false_alarm": self.false_alarm, "score": "log-odds of failure"}


__all__ = ["ServedMonitor", "MonitorTap", "MonitorError", "MONITOR_ACTIONS"]

"""Read what the pipeline stages wrote into a run directory, for the report.

A run directory holds one *sub-run* per policy (``<run>/<label>/`` with rollouts/,
activations/, sae/, events/, rankings/, experiments/, as ``eventsae demo`` writes
it), or is itself a single sub-run (a run built with the stage commands). Every
reader here returns ``None`` when the stage's output is absent, so the report can
say "not run" instead of failing; a file that exists but cannot be read raises.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import pandas as pd

from eventsae import rundir
from eventsae.layout import (
    DIAGNOSTICS_FILE,
    GALLERY_FILE,
    HEATMAP_FILE,
    OVERLAP_CSV,
    PHASE_RANKINGS_FILE,
    PLAN_FILE,
    RANKINGS_FILE,
    SKIPPED_FILE,
    STABILITY_FILE,
    RunLayout,
)
from eventsae.rundir import RunDirError

log = logging.getLogger(__name__)

def _read_csv(path: Path) -> pd.DataFrame | None:
    if not path.exists():
        return None
    try:
        return pd.read_csv(path)
    except pd.errors.EmptyDataError:
        return pd.DataFrame()
    except (pd.errors.ParserError, UnicodeDecodeError) as exc:
        raise RunDirError(f"{path} is not a readable CSV table ({exc})") from exc


def _read_parquet(path: Path) -> pd.DataFrame | None:
    if not path.exists():
        return None
    try:
        return pd.read_parquet(path)
    except Exception as exc:  # pyarrow raises several error types for corrupt files
        raise RunDirError(f"{path} is not a readable parquet table ({exc})") from exc


def _read_json(path: Path):
    return rundir.read_json(path) if path.exists() else None


@dataclass
class SubRun:
    """One policy's part of a run directory."""

    root: Path
    label: str
    main_site: str | None = None  # from the demo config, when known

    @property
    def layout(self) -> RunLayout:
        return RunLayout(self.root)

    # ------------------------------------------------------------------ identity
    @cached_property
    def record_config(self) -> dict:
        meta = _read_json(self.layout.rollouts_config)
        return (meta or {}).get("config", {})

    @property
    def policy_name(self) -> str:
        return str(self.record_config.get("policy_name") or self.record_config.get("policy") or self.label)

    @property
    def suite(self) -> str:
        return str(self.record_config.get("suite", "default"))

    # ------------------------------------------------------------------ rollouts
    @cached_property
    def episodes(self) -> pd.DataFrame | None:
        """One row per recorded episode (episode, task, instruction, variation, seed, length, success)."""
        if not self.layout.episodes.exists():
            return None
        from eventsae.rollouts import Rollouts

        try:
            return Rollouts.open(self.root).episode_table()
        except RunDirError:
            return None

    def frames(self, episode: int) -> np.ndarray:
        from eventsae.rollouts import Rollouts

        return Rollouts.open(self.root).frames(int(episode))

    # ------------------------------------------------------------------ SAEs
    def sae_sites(self) -> list[str]:
        root = self.layout.sae_root
        if not root.exists():
            return []
        return sorted(p.name for p in root.iterdir() if (p / DIAGNOSTICS_FILE).exists())

    def sae_diagnostics(self, site: str) -> dict | None:
        return _read_json(self.layout.sae_diagnostics(site))

    # ------------------------------------------------------------------ events
    @cached_property
    def keyframes(self) -> pd.DataFrame | None:
        return _read_parquet(self.layout.keyframes)

    @cached_property
    def clusters(self) -> pd.DataFrame | None:
        """Clustered events: one row per keyframe event (episode, task, t, cluster, recurring, ...)."""
        return _read_parquet(self.layout.clusters)

    @cached_property
    def cluster_table(self) -> pd.DataFrame | None:
        return _read_parquet(self.layout.cluster_table)

    @cached_property
    def event_stats(self) -> pd.DataFrame | None:
        return _read_csv(self.layout.event_stats)

    @cached_property
    def labels(self) -> dict | None:
        return _read_json(self.layout.labels)

    def label_of(self, cluster) -> dict:
        lab = (self.labels or {}).get(str(cluster)) or {}
        return lab if isinstance(lab, dict) else {}

    # ------------------------------------------------------------------ rankings
    def ranked_sites(self) -> list[str]:
        root = self.layout.rankings_root
        if not root.exists():
            return []
        return sorted(p.name for p in root.iterdir() if rundir.is_complete(p))

    def rankings(self, site: str) -> dict | None:
        return _read_json(self.layout.rankings(site) / RANKINGS_FILE)

    def heatmap(self, site: str) -> pd.DataFrame | None:
        return _read_csv(self.layout.rankings(site) / HEATMAP_FILE)

    def overlap(self, site: str) -> pd.DataFrame | None:
        return _read_csv(self.layout.rankings(site) / OVERLAP_CSV)

    def phase_rankings(self, site: str) -> pd.DataFrame | None:
        """One row per ranked phase of ``rankings/<site>/phase_rankings.json`` (``ranking.phases.phase_summary``;
        a skipped one: a row with the reason), if written."""
        from eventsae.ranking.phases import phase_summary

        doc = _read_json(self.layout.rankings(site) / PHASE_RANKINGS_FILE)
        return None if doc is None else phase_summary(doc)

    def stability(self, site: str) -> pd.DataFrame | None:
        """The rankings' split-half top-K agreement (``rankings/<site>/stability.csv``), if computed."""
        return _read_csv(self.layout.rankings(site) / STABILITY_FILE)

    @property
    def site_choice(self) -> dict | None:
        """The demo's choice of intervention site by Hooked SR (``experiments/site_choice.json``), if made."""
        return _read_json(self.layout.site_choice)

    @property
    def primary_site(self) -> str | None:
        """The site the closed-loop experiments centre on: the study's site choice, else the demo's first
        site, else the zero-out site."""
        if self.site_choice and self.site_choice.get("site"):
            return str(self.site_choice["site"])
        if self.main_site:
            return self.main_site
        plan = self.plan("zero_out")
        if plan and plan.get("meta", {}).get("site"):
            return plan["meta"]["site"]
        ranked = self.ranked_sites()
        return ranked[0] if ranked else None

    def parity(self) -> list[dict]:
        """The recorded parity check of every site (``experiments/parity/<site>/parity.json``), in site order."""
        from eventsae.experiments.parity import read_parity

        return read_parity(self.root)

    # ------------------------------------------------------------------ experiments
    def experiment_dir(self, name: str) -> Path:
        return self.layout.experiment(name)

    def plan(self, name: str) -> dict | None:
        return _read_json(self.experiment_dir(name) / PLAN_FILE)

    def instances(self, kind: str) -> list[str]:
        """Experiment folders of one kind: ``zero_out`` first, then ``zero_out__<stream>`` (other streams' sites)."""
        root = self.layout.experiments
        if not root.exists():
            return []
        extra = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith(kind + "__"))
        return ([kind] if (root / kind).is_dir() else []) + extra

    def table(self, experiment: str, table: str) -> pd.DataFrame | None:
        return _read_csv(self.experiment_dir(experiment) / f"{table}.csv")

    def skipped(self, experiment: str) -> str | None:
        """The recorded reason an experiment was not run (``SKIPPED.json``), if any."""
        meta = _read_json(self.experiment_dir(experiment) / SKIPPED_FILE)
        return None if meta is None else str(meta.get("reason", "skipped"))

    def probe_tables(self) -> dict[str, pd.DataFrame | None]:
        root = self.experiment_dir("probes")
        if not root.exists():
            return {}
        return {p.stem: _read_csv(p) for p in sorted(root.glob("*.csv"))}

    # ------------------------------------------------------------------ failure monitors
    def monitors(self) -> dict[str, dict]:
        """{site: monitor.json} of the monitors ``eventsae monitor train`` wrote into this sub-run (their held-out
        metrics, per probe: the SAE-code monitor, the raw-activation probe, App. L's success probe)."""
        from eventsae.monitor.stage import MONITOR_FILE

        root = self.layout.monitors
        if not root.is_dir():
            return {}
        out = {}
        for folder in sorted(p for p in root.iterdir() if p.is_dir()):
            meta = _read_json(self.layout.monitor(folder.name) / MONITOR_FILE)
            if meta:
                out[str(meta.get("site", folder.name))] = meta
        return out

    @cached_property
    def served_monitor(self) -> dict | None:
        """A served run's per-step failure scores (``eventsae serve --monitor``): ``steps`` (episode, t, score,
        intervention_id, success of the logged episodes' scored steps), ``threshold`` and ``action`` (from the first
        scored request of serve/requests.jsonl) and ``folder`` (the monitor served, from serve/config.json); None for a
        run that was not served with a monitor."""
        requests = self.layout.serve_requests
        if not requests.exists() or not self.layout.episodes.exists():
            return None
        described = None
        with open(requests, encoding="utf-8") as f:
            for line in f:
                row = json.loads(line)
                mon = row.get("monitor") if row.get("kind") == "infer" else None
                if isinstance(mon, dict) and mon.get("threshold") is not None:
                    described = mon
                    break
        if described is None:
            return None
        from eventsae.rollouts import Rollouts

        steps = Rollouts.open(self.root).steps()
        if "monitor_score" not in steps.columns:
            return None
        scored = np.isfinite(steps["monitor_score"].to_numpy(np.float64))
        if not scored.any():
            return None
        keep = [c for c in ("episode", "t", "monitor_score", "intervention_id", "success") if c in steps.columns]
        table = pd.DataFrame(steps.loc[scored, keep]).rename(columns={"monitor_score": "score"}).reset_index(drop=True)
        config = _read_json(self.layout.serve_config) or {}
        return {"steps": table,
                "threshold": float(described["threshold"]), "action": described.get("action"),
                "folder": config.get("monitor")}

    def gallery(self) -> list[dict]:
        """Paired baseline / intervention rollouts saved by the gallery experiment (:mod:`eventsae.experiments.defs.gallery`)."""
        root = self.experiment_dir("gallery")
        index = _read_json(root / GALLERY_FILE)
        if not index:
            return []
        out = []
        for item in index.get("items", []):
            path = root / item["file"]
            if not path.exists():
                raise RunDirError(f"{root / GALLERY_FILE} names {item['file']}, which is missing")
            with np.load(path) as f:
                out.append({**item, "baseline_frames": f["baseline_frames"], "intervention_frames": f["intervention_frames"],
                            "baseline_steps": f["baseline_steps"], "intervention_steps": f["intervention_steps"]})
        return out

    def has_any(self) -> bool:
        return any(p.exists() for p in self.layout.stage_folders)


@dataclass
class RunData:
    """A run directory as the report sees it."""

    root: Path
    subruns: list[SubRun]
    demo_config: dict | None
    timings: dict | None

    @classmethod
    def open(cls, run_dir: Path) -> "RunData":
        root = Path(run_dir)
        if not root.is_dir():
            raise RunDirError(f"{root} is not a run directory (it does not exist)")
        lay = RunLayout(root)
        demo_meta = _read_json(lay.study_config)
        demo_cfg = (demo_meta or {}).get("config")
        timings = _read_json(lay.study_timings)
        subs: list[SubRun] = []
        if demo_cfg:
            for p in demo_cfg.get("policies", []):
                label = p.get("label") or Path(p["policy"]).name  # as PolicyPlan.name
                sites = p.get("sites") or []
                subs.append(SubRun(lay.sub_run(label).root, label, sites[0] if sites else None))
        else:
            own = SubRun(root, root.name)
            if own.has_any():
                subs.append(own)
            else:
                for child in sorted(p for p in root.iterdir() if p.is_dir() and p not in (lay.report, lay.study)):
                    sub = SubRun(child, child.name)
                    if sub.has_any():
                        subs.append(sub)
        if not subs:
            raise RunDirError(f"{root} holds no pipeline outputs (no rollouts/, sae/, events/, rankings/ or experiments/)")
        return cls(root=root, subruns=subs, demo_config=demo_cfg, timings=timings)


def dumps(obj) -> str:
    return json.dumps(obj, indent=2, sort_keys=True, default=str)


__all__ = ["RunData", "SubRun"]

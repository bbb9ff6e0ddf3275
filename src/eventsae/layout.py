"""The run directory: every path of a run, named once.

A run (or, in a study, each policy's sub-run ``<run>/<label>/``) holds::

    rollouts/                   config.json, COMPLETE.json, episodes/episode_<id>.parquet (+ frames, sim states)
    activations/<site>/         meta.json, index parquet, rows.zarr             (eventsae.store)
    sae/<site>/                 SAE weights, diagnostics.json                   (eventsae.sae)
    events/                     keyframes.parquet, bundles/, clusters.parquet, cluster_table.parquet,
                                event_stats.csv, labels.json, stages/<stage>/   (eventsae.events)
    codes/<site>/<agg>/         per-step SAE codes                              (eventsae.ranking.codes)
    attribution/<site>/         attribution.npz (per-feature action change)     (eventsae.ranking.attribution)
    rankings/<site>/            rankings.json, features.parquet, heatmap.csv    (eventsae.ranking.scoring)
    experiments/                trials.sqlite, site_choice.json, <experiment>/, parity/<site>/
                                                                                (eventsae.experiments)
    serve/                      config.json, requests.jsonl, interventions.jsonl (eventsae.serve)

and a study's top level adds ``demo/`` (config.json, timings.json) and ``report/``.
:class:`RunLayout` is the only place these paths are joined, and the names of the files inside the stage folders
that more than one module opens are the constants below (a stage's ``config.json`` and ``COMPLETE.json`` are
:data:`eventsae.rundir.STAGE_CONFIG` and :data:`eventsae.rundir.COMPLETE_FILE`). The names are the ones on disk:
changing one makes the runs already recorded unreadable.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

# rankings/<site>/ (eventsae.ranking.scoring, eventsae.ranking.phases)
RANKINGS_FILE = "rankings.json"  # the top-K of each ranking and the ranking's settings
SCORES_FILE = "scores.npz"  # every alive feature's score under each ranking
FEATURES_FILE = "features.parquet"
CLUSTERS_FILE = "clusters.parquet"  # also events/clusters.parquet (the events stage's clustered events)
OVERLAP_CSV = "overlap.csv"
OVERLAP_MD = "overlap.md"
HEATMAP_FILE = "heatmap.csv"
STABILITY_FILE = "stability.csv"
PHASE_RANKINGS_FILE = "phase_rankings.json"
PHASE_SCORES_FILE = "phase_scores.parquet"
# attribution/<site>/ (eventsae.ranking.attribution)
ATTRIBUTION_FILE = "attribution.npz"
# sae/<site>/ (eventsae.sae.diagnostics; the SAE's own files are eventsae.sae.files')
DIAGNOSTICS_FILE = "diagnostics.json"
FEATURE_STATS_FILE = "feature_stats.parquet"
TRAIN_LOG_FILE = "train_log.jsonl"
# events/ and its stages' folders (eventsae.events)
KEYFRAMES_FILE = "keyframes.parquet"
FAILURES_FILE = "failures.json"  # the episodes a stage could not use, and why
# experiments/<experiment>/ (eventsae.experiments)
PLAN_FILE = "plan.json"  # a trial experiment's plan
SKIPPED_FILE = "SKIPPED.json"  # why a study did not run an experiment
GALLERY_FILE = "gallery.json"  # the gallery's index of its clips

_EPISODE_FILE = re.compile(r"^episode_(\d+)\.parquet$")


def episode_name(episode: int) -> str:
    """The name of an episode's entries: ``episode_000042`` (its zarr groups; its parquet files' stem)."""
    return f"episode_{episode:06d}"


def episode_file(episode: int) -> str:
    """The file name of an episode's parquet table: ``episode_000042.parquet``."""
    return f"{episode_name(episode)}.parquet"


def episode_ids(folder: Path) -> list[int]:
    """The ids of the episode tables (``episode_<id>.parquet``) in ``folder``, sorted (FileNotFoundError when the
    folder is missing)."""
    return sorted(int(m.group(1)) for f in Path(folder).iterdir() if (m := _EPISODE_FILE.match(f.name)))


@dataclass(frozen=True)
class RunLayout:
    """The paths of one run directory (nothing is created or checked here)."""

    root: Path

    def __init__(self, root: Path | str):
        object.__setattr__(self, "root", Path(root))

    # -- a study's sub-runs and its own files ------------------------------------------------------

    def sub_run(self, label: str) -> RunLayout:
        """The sub-run of one policy of a study: ``<run>/<label>/``."""
        return RunLayout(self.root / label)

    @property
    def stage_folders(self) -> tuple[Path, ...]:
        """The folders the pipeline's stages write (one exists once a stage has run)."""
        return (self.rollouts, self.activations_root, self.sae_root, self.events, self.rankings_root, self.experiments)

    @property
    def study(self) -> Path:
        """The study's own folder (config.json, timings.json)."""
        return self.root / "demo"

    @property
    def study_config(self) -> Path:
        return self.study / "config.json"

    @property
    def study_timings(self) -> Path:
        return self.study / "timings.json"

    @property
    def report(self) -> Path:
        return self.root / "report"

    # -- record ------------------------------------------------------------------------------------

    @property
    def trained_policy(self) -> Path:
        """The checkpoint a study's train stage writes for a policy trained in the run (``PolicyPlan.train_seed``)."""
        return self.root / "policy"

    @property
    def rollouts(self) -> Path:
        return self.root / "rollouts"

    @property
    def rollouts_config(self) -> Path:
        return self.rollouts / "config.json"

    @property
    def episodes(self) -> Path:
        """One parquet file per episode (and its frames and sim states)."""
        return self.rollouts / "episodes"

    @property
    def activations_root(self) -> Path:
        return self.root / "activations"

    def activations(self, site: str) -> Path:
        return self.activations_root / site

    # -- SAE ---------------------------------------------------------------------------------------

    @property
    def sae_root(self) -> Path:
        return self.root / "sae"

    def sae(self, site: str) -> Path:
        return self.sae_root / site

    def sae_diagnostics(self, site: str) -> Path:
        return self.sae(site) / DIAGNOSTICS_FILE

    # -- events ------------------------------------------------------------------------------------

    @property
    def events(self) -> Path:
        return self.root / "events"

    @property
    def keyframes(self) -> Path:
        return self.events / KEYFRAMES_FILE

    def events_stage(self, name: str) -> Path:
        """Bookkeeping folder of one events-family stage (keyframes, events, annotate_<backend>)."""
        return self.events / "stages" / name

    @property
    def bundles(self) -> Path:
        return self.events / "bundles"

    @property
    def clusters(self) -> Path:
        return self.events / CLUSTERS_FILE

    @property
    def cluster_table(self) -> Path:
        return self.events / "cluster_table.parquet"

    @property
    def descriptors(self) -> Path:
        """Event descriptors [n_events, d] (npy), rows in clusters.parquet order."""
        return self.events / "descriptors.npy"

    @property
    def event_stats(self) -> Path:
        return self.events / "event_stats.csv"

    @property
    def labels(self) -> Path:
        return self.events / "labels.json"

    def labels_of(self, labeller: str) -> Path:
        """One labeller's own labels (``labels.json`` is a copy of the latest one's)."""
        return self.events / f"labels_{labeller}.json"

    @property
    def labels_failures(self) -> Path:
        return self.events / "labels_failures.json"

    # -- codes and rankings ------------------------------------------------------------------------

    def codes(self, site: str, aggregation_tag: str) -> Path:
        return self.root / "codes" / site / aggregation_tag

    def raw_codes(self, site: str, aggregation_tag: str) -> Path:
        """Raw activations aggregated like the codes (the probes' baseline input)."""
        return self.root / "codes" / site / f"raw-{aggregation_tag}"

    @property
    def rankings_root(self) -> Path:
        return self.root / "rankings"

    def rankings(self, site: str) -> Path:
        return self.rankings_root / site

    def attribution(self, site: str) -> Path:
        """The action-space attribution of a site's features (eventsae.ranking.attribution)."""
        return self.root / "attribution" / site

    # -- experiments -------------------------------------------------------------------------------

    @property
    def experiments(self) -> Path:
        return self.root / "experiments"

    def experiment(self, name: str) -> Path:
        return self.experiments / name

    @property
    def trials_db(self) -> Path:
        return self.experiments / "trials.sqlite"

    @property
    def site_choice(self) -> Path:
        return self.experiments / "site_choice.json"

    @property
    def parity_root(self) -> Path:
        """The parity checks of the run's sites (eventsae.experiments.parity): ``experiments/parity/``."""
        return self.experiments / "parity"

    def parity(self, site: str) -> Path:
        """One site's parity check: ``experiments/parity/<site>/`` (config.json, parity.json, COMPLETE.json)."""
        return self.parity_root / site

    @property
    def gallery(self) -> Path:
        return self.experiment("gallery")

    # -- monitors (per-step failure probes on a site's codes) ------------------------------------------

    @property
    def monitors(self) -> Path:
        """The folder of every site's monitor (``monitor/<site>/``)."""
        return self.root / "monitor"

    def monitor(self, site: str) -> Path:
        """``eventsae monitor train``: monitor.json, probe.npz, metrics.{csv,md}, scores.parquet."""
        return self.monitors / site

    # -- serve (a policy server's own files; its episodes go to rollouts/) ---------------------------

    @property
    def serve(self) -> Path:
        """``eventsae serve``: config.json, requests.jsonl, interventions.jsonl, api_key."""
        return self.root / "serve"

    @property
    def serve_config(self) -> Path:
        return self.serve / "config.json"

    @property
    def serve_requests(self) -> Path:
        """One JSON line per request and response (appended as they happen)."""
        return self.serve / "requests.jsonl"

    @property
    def serve_interventions(self) -> Path:
        """One JSON line per intervention id: its spec and when it was set."""
        return self.serve / "interventions.jsonl"

    @property
    def serve_api_key(self) -> Path:
        """The key a server generated for control messages when none was given (mode 0600)."""
        return self.serve / "api_key"

"""``eventsae report``: assemble ``<run>/report/`` from the stage outputs.

Layout of ``<run>/report/``::

    index.html          the self-contained page (figures embedded as base64 PNG)
    tables/<id>.csv     numbers (SR as fractions, *_lo/*_hi 95% interval columns)
    tables/<id>.md      the same rows formatted (SR in %, ΔSR in pp, "value [lo, hi]")
    tables.md           every table in one Markdown file
    figures/<id>.png    every figure, and the same as .svg
    manifest.json       sections (ok / not run + reason), figures and tables with their files

The folder is built under a temporary name and swapped in at the end, so a report
is always complete or absent.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import os
import shutil
import tempfile
from pathlib import Path
from typing import Sequence, cast

from eventsae import __version__, rundir
from eventsae.config import ReportConfig
from eventsae.experiments.registry import ReportSection
from eventsae.layout import RunLayout
from eventsae.refs import resolve_ref
from eventsae.report import figures as F
from eventsae.report import tables as T
from eventsae.report.collect import RunData
from eventsae.report.html import Section, headline_html, page

log = logging.getLogger(__name__)


def report_dir(run_dir: Path) -> Path:
    return RunLayout(run_dir).report


def _reasons(run: RunData, experiments: Sequence[str], stage_hint: str) -> str:
    """Why a section is empty: recorded skip reasons, else which stage to run."""
    notes = []
    for sub in run.subruns:
        for name in experiments:
            r = sub.skipped(name)
            if r:
                notes.append(f"{sub.label}: {r}")
    return "; ".join(notes) if notes else stage_hint


_T = "eventsae.report.tables:"
# The report's own sections, around those of the experiments (each experiment's spec carries its sections:
# eventsae.experiments.registry.ReportSection); their figures are drawn in _own_figures.
OWN_SECTIONS = (
    ReportSection("summary", "Headline numbers", 0, tables=(("primary_contrast", _T + "primary_contrast_table"),),
                  not_run="no closed-loop experiments in this run (eventsae demo --stage experiments)"),
    ReportSection("parity", "Parity check of the hook", 15, tables=(("parity", _T + "parity_table"),),
                  not_run="no parity check recorded (it runs before every closed-loop sweep that edits a site)"),
    ReportSection("events", "Keyframes and event clusters", 30, tables=(("event_stats", _T + "event_stats_table"),),
                  not_run="no keyframes or event clusters (eventsae keyframes, eventsae events)"),
    ReportSection("heatmaps", "Event-feature heatmaps", 40, not_run="no rankings (eventsae rank)"),
    ReportSection("overlap", "Ranking overlap", 50, tables=(("ranking_overlap", _T + "overlap_table"),
                                                             ("ranking_stability", _T + "stability_table"),
                                                             ("phase_rankings", _T + "phase_ranking_table")),
                  not_run="no rankings (eventsae rank)"),
    ReportSection("monitor", "Failure monitor", 125, tables=(("monitor", _T + "monitor_table"),),
                  figures=("eventsae.report.figures:monitor_scores_figure",), optional=True,
                  not_run="no failure monitor (eventsae monitor train; eventsae serve --monitor)"),
    ReportSection("timings", "Wall time per stage", 1000, tables=(("timings", _T + "timings_table"),),
                  not_run="no timings (the run was not made by eventsae demo)"),
)


def report_sections() -> list[tuple[ReportSection, str | None]]:
    """Every section of the report in order, each with the experiment whose spec carries it (None: the report's
    own)."""
    from eventsae.experiments.registry import EXPERIMENTS, get_experiment

    rows: list[tuple[ReportSection, str | None]] = [(sec, None) for sec in OWN_SECTIONS]
    rows += [(sec, name) for name in EXPERIMENTS for sec in get_experiment(name).report]
    ids = [sec.id for sec, _ in rows]
    if len(ids) != len(set(ids)):
        raise RuntimeError(f"duplicate section ids in the report: {ids}")
    return sorted(rows, key=lambda row: row[0].order)


def _own_figures(run: RunData, cfg: ReportConfig) -> dict[str, list]:
    """The figures of the report's own sections: the heatmaps, the cluster space and the bundles."""
    heat, space, bundle = [], [], []
    for sub in run.subruns:
        sites = cfg.heatmap_sites or ([sub.primary_site] if sub.primary_site else sub.ranked_sites()[:1])
        for site in sites:
            if site in sub.ranked_sites():
                f = F.heatmap_figure(sub, site)
                if f:
                    heat.append(f)
        if (f := F.cluster_space_figure(sub)):
            space.append(f)
        if (f := F.bundles_figure(sub, cfg.bundle_rows)):
            bundle.append(f)
    return {"heatmaps": heat, "events": space + bundle}


def _figures(run: RunData, refs: Sequence) -> list:
    out = []
    for ref in refs:
        got = resolve_ref(ref)(run)
        out += [f for f in got if f] if isinstance(got, list) else [got] if got else []
    return out


def _section(run: RunData, sec: ReportSection, owner: str | None, tabs: dict, own_figs: dict) -> Section:
    """One section of the page from its row: its tables (of ``tabs``), figures, notes and the hint when empty."""
    tables = [cast(T.ReportTable, tabs[tid]) for tid, _ in sec.tables if tabs.get(tid) is not None]
    explained = resolve_ref(sec.explain)(run) if sec.explain is not None else ""
    skips = list(sec.skips) or ([owner] if owner else [])
    not_run = explained or (_reasons(run, skips, sec.not_run) if skips else sec.not_run)
    return Section(sec.id, sec.title, tables=tables, figures=own_figs.get(sec.id, []) + _figures(run, sec.figures),
                   notes=resolve_ref(sec.notes)(run) if sec.notes is not None else [], not_run=not_run)


def build_sections(run: RunData, cfg: ReportConfig) -> list[Section]:
    rows = report_sections()
    tabs: dict[str, T.ReportTable | None] = {}
    for sec, _ in rows:
        for tid, ref in sec.tables:
            if tid not in tabs:
                tabs[tid] = resolve_ref(ref)(run)
    family = T.holm_adjust(tabs)
    for tab in tabs.values():
        if tab is not None and "detectable_drop" in tab.data.columns:
            tab.caption += " " + T.POWER_CAPTION
    own_figs = _own_figures(run, cfg)
    secs = []
    for sec, owner in rows:
        s = _section(run, sec, owner, tabs, own_figs)
        if not (sec.optional and s.empty):  # an optional section only where the run has its outputs
            secs.append(s)
    heads = T.headline(run, tabs)
    has_head = any(h.get("raw_sr") or h["zero_out"] or h.get("primary") for h in heads)
    summary = next(s for s in secs if s.id == "summary")
    summary.lead = (
        "The primary contrast is the one test declared in the config before any trial ran (two-sided, at its "
        "declared α); everything else is exploratory. Success rates (SR) carry 95% Wilson intervals and changes "
        "in SR (ΔSR) paired 95% intervals over the shared episode seeds; p vs baseline is the two-sided "
        "sign-flip test over seeds, Holm-adjusted within each policy's family of "
        + (", ".join(f"{k}: {v}" for k, v in family.items()) or "no") + " p-values.")
    summary.extra_html = headline_html(heads) if has_head else ""
    return secs


_BUILDER = ".builder_pid"  # in a report being built: the pid of the process building it


def _remove_stale_builds(run_dir: Path) -> None:
    """Remove the temporary folders of report builds whose process is gone (a killed ``eventsae report``)."""
    for tmp in run_dir.glob(".report.*"):
        if not tmp.is_dir():
            continue
        try:
            pid = int((tmp / _BUILDER).read_text())
        except (OSError, ValueError):
            pid = None
        if pid is not None and pid != os.getpid() and Path(f"/proc/{pid}").exists():
            continue  # another report is being built there now
        if pid is None and not tmp.name.startswith(".report.old."):
            continue  # not ours to judge (a build of an older version): left alone
        shutil.rmtree(tmp, ignore_errors=True)
        log.info("report: removed %s, left by a build that was stopped", tmp)


def build_report(run_dir: Path, cfg: ReportConfig | None = None) -> Path:
    """Write ``<run>/report/`` (see the module docstring); returns the path of index.html."""
    cfg = cfg or ReportConfig()
    run_dir = Path(run_dir)
    run = RunData.open(run_dir)
    sections = build_sections(run, cfg)
    final = report_dir(run_dir)
    _remove_stale_builds(run_dir)
    tmp = Path(tempfile.mkdtemp(prefix=".report.", dir=run_dir))
    try:
        (tmp / _BUILDER).write_text(str(os.getpid()))
        (tmp / "tables").mkdir()
        (tmp / "figures").mkdir()
        manifest = {"generated": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"), "run": str(run_dir.resolve()),
                    "eventsae_version": __version__, "git_sha": rundir.git_sha(), "policies": [s.label for s in run.subruns],
                    "sections": [], "figures": [], "tables": []}
        all_md = [f"# {cfg.title}\n"]
        for s in sections:
            manifest["sections"].append({"id": s.id, "title": s.title, "status": s.status,
                                         "note": s.not_run if s.empty else "", "figures": [f.id for f in s.figures],
                                         "tables": [t.id for t in s.tables]})
            for t in s.tables:
                disp = t.display()
                md = T.markdown(disp)
                (tmp / "tables" / f"{t.id}.csv").write_text(t.data.to_csv(index=False))
                (tmp / "tables" / f"{t.id}.md").write_text(f"### {t.title}\n\n{md}\n{t.caption}\n")
                all_md.append(f"## {t.title}\n\n{md}\n{t.caption}\n")
                manifest["tables"].append({"id": t.id, "title": t.title, "section": s.id, "rows": int(len(t.data)),
                                           "csv": f"tables/{t.id}.csv", "md": f"tables/{t.id}.md", "missing": t.missing})
            for f in s.figures:
                (tmp / "figures" / f"{f.id}.png").write_bytes(f.png)
                (tmp / "figures" / f"{f.id}.svg").write_bytes(f.svg)
                manifest["figures"].append({"id": f.id, "title": f.title, "section": s.id, "png": f"figures/{f.id}.png",
                                            "svg": f"figures/{f.id}.svg"})
        ids = [f["id"] for f in manifest["figures"]]
        if len(ids) != len(set(ids)):
            raise RuntimeError(f"duplicate figure ids in the report: {ids}")
        meta = f"{run_dir.resolve()} · policies: {', '.join(s.label for s in run.subruns)} · generated {manifest['generated']}"
        footer = f"eventsae {__version__}" + (f" · git {manifest['git_sha'][:10]}" if manifest["git_sha"] else "")
        cfg_json = json.dumps(run.demo_config, indent=2, sort_keys=True) if run.demo_config else ""
        (tmp / "index.html").write_text(page(cfg.title, meta, sections, cfg_json, footer), encoding="utf-8")
        (tmp / "tables.md").write_text("\n".join(all_md))
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
        old = None
        if final.exists():
            old = final.with_name(f".report.old.{tmp.name.split('.')[-1]}")
            final.rename(old)
        (tmp / _BUILDER).unlink()
        tmp.rename(final)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("report: %d figures, %d tables -> %s", len(manifest["figures"]), len(manifest["tables"]), final / "index.html")
    return final / "index.html"


__all__ = ["ReportConfig", "OWN_SECTIONS", "build_report", "build_sections", "report_sections", "report_dir"]

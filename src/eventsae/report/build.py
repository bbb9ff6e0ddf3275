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
from typing import cast

from eventsae import __version__, rundir
from eventsae.config import ReportConfig
from eventsae.layout import RunLayout
from eventsae.report import figures as F
from eventsae.report import tables as T
from eventsae.report.collect import RunData
from eventsae.report.html import Section, headline_html, page

log = logging.getLogger(__name__)


def report_dir(run_dir: Path) -> Path:
    return RunLayout(run_dir).report


def _reasons(run: RunData, experiments: list[str], stage_hint: str) -> str:
    """Why a section is empty: recorded skip reasons, else which stage to run."""
    notes = []
    for sub in run.subruns:
        for name in experiments:
            r = sub.skipped(name)
            if r:
                notes.append(f"{sub.label}: {r}")
    return "; ".join(notes) if notes else stage_hint


def build_sections(run: RunData, cfg: ReportConfig) -> list[Section]:
    tabs = {name: fn(run) for name, fn in T.BUILDERS.items()}
    family = T.holm_adjust(tabs)
    for tab in tabs.values():
        if tab is not None and "detectable_drop" in tab.data.columns:
            tab.caption += " " + T.POWER_CAPTION
    figs_heat, figs_space, figs_bundle, figs_pair = [], [], [], []
    gallery_notes = []
    for sub in run.subruns:
        sites = cfg.heatmap_sites or ([sub.primary_site] if sub.primary_site else sub.ranked_sites()[:1])
        for site in sites:
            if site in sub.ranked_sites():
                f = F.heatmap_figure(sub, site)
                if f:
                    figs_heat.append(f)
        if (f := F.cluster_space_figure(sub)):
            figs_space.append(f)
        if (f := F.bundles_figure(sub, cfg.bundle_rows)):
            figs_bundle.append(f)
        if (f := F.paired_frames_figure(sub)):
            figs_pair.append(f)
        else:
            g = rundir.read_json(sub.experiment_dir("gallery") / "gallery.json") if (sub.experiment_dir("gallery") / "gallery.json").exists() else None
            if g and g.get("note"):
                gallery_notes.append(f"{sub.label}: {g['note']}")
    heads = T.headline(run, tabs)
    has_head = any(h.get("raw_sr") or h["zero_out"] or h.get("primary") for h in heads)
    t = lambda name: [cast(T.ReportTable, tabs[name])] if tabs.get(name) is not None else []  # noqa: E731
    secs = [
        Section("summary", "Headline numbers",
                "The primary contrast is the one test declared in the config before any trial ran (two-sided, at its "
                "declared α); everything else is exploratory. Success rates (SR) carry 95% Wilson intervals and changes "
                "in SR (ΔSR) paired 95% intervals over the shared episode seeds; p vs baseline is the two-sided "
                "sign-flip test over seeds, Holm-adjusted within each policy's family of "
                + (", ".join(f"{k}: {v}" for k, v in family.items()) or "no") + " p-values.",
                extra_html=headline_html(heads) if has_head else "", tables=t("primary_contrast"),
                not_run="no closed-loop experiments in this run (eventsae demo --stage experiments)"),
        Section("calibration", "Calibration against a planted circuit", tables=t("calibration") + t("calibration_criteria"),
                not_run=_reasons(run, ["calibration"], "no planted policy in this study (eventsae demo --profile control)")),
        Section("fidelity", "SAE fidelity", tables=t("sae_fidelity"), notes=_site_choice_notes(run),
                not_run=_reasons(run, ["fidelity"], "no SAEs trained (eventsae sae train)")),
        Section("events", "Keyframes and event clusters", tables=t("event_stats"), figures=figs_space + figs_bundle,
                not_run="no keyframes or event clusters (eventsae keyframes, eventsae events)"),
        Section("heatmaps", "Event-feature heatmaps", figures=figs_heat,
                not_run="no rankings (eventsae rank)"),
        Section("overlap", "Ranking overlap", tables=t("ranking_overlap") + t("ranking_stability"), not_run="no rankings (eventsae rank)"),
        Section("zero-out", "Zero-out per ranking", tables=t("zero_out"), figures=[f for f in [F.delta_vs_size_figure(run)] if f],
                not_run=_reasons(run, ["zero_out"], "no zero-out experiment (eventsae evaluate zero-out)")),
        Section("topk", "Per-feature top-K", tables=t("topk"), figures=[f for f in [F.topk_bars_figure(run)] if f],
                not_run=_reasons(run, ["zero_out"], "no zero-out experiment (eventsae evaluate zero-out)")),
        Section("alpha", "Dose-response (α sweep)", figures=[f for f in [F.alpha_sweep_figure(run)] if f], tables=t("alpha_sweep"),
                not_run=_reasons(run, ["alpha_sweep"], "no α sweep (eventsae evaluate alpha-sweep)")),
        Section("target-offtarget", "Target / off-target", tables=t("target_offtarget"),
                not_run=_reasons(run, ["target_offtarget"], "no target/off-target probe (eventsae evaluate target-offtarget)")),
        Section("joint-dropout", "Joint dropout", tables=t("joint_dropout"),
                not_run=_reasons(run, ["joint_dropout"], "no joint dropout (eventsae evaluate joint-dropout)")),
        Section("steering", "Decoder steering vs random control", tables=t("steering"),
                not_run=_reasons(run, ["steering"], "no steering experiment (eventsae evaluate steering)")),
        Section("probes", "Success-prediction probes", tables=t("probes"),
                not_run=_reasons(run, ["probes"], "no probes (eventsae evaluate probes)")),
        Section("hook-sites", "Hook-site comparison", tables=t("hook_sites"), figures=[f for f in [F.hook_sites_figure(run)] if f],
                not_run=_reasons(run, ["hook_sites"], "no hook-site comparison (eventsae evaluate hook-sites)")),
        Section("gallery", "Paired rollouts of the strongest features", figures=figs_pair,
                not_run="; ".join(gallery_notes) or _reasons(run, ["gallery"], "no paired rollouts (eventsae demo --stage experiments)")),
        Section("timings", "Wall time per stage", tables=t("timings"), not_run="no timings (the run was not made by eventsae demo)"),
    ]
    return secs


def _site_choice_notes(run: RunData) -> list[str]:
    """One line per policy: which site the experiments intervene at, why, and which sites were refused."""
    notes = []
    for sub in run.subruns:
        choice = sub.site_choice
        if not choice:
            continue
        cands = ", ".join(f"{c['site']} {100 * c['hooked_sr']:.1f}%" for c in choice.get("candidates", []))
        per = choice.get("per_stream") or {}
        more = [s for s in per.values() if s != choice["site"]]
        tail = f" Zero-out also runs at each other stream's site: {', '.join(more)}." if more else ""
        refused = "".join(f" Refused: {s}: {r}." for s, r in (choice.get("refused") or {}).items())
        secondary = [s for s in choice.get("secondary") or [] if s not in more]
        sec = f" Secondary sites (fidelity and joint dropout only): {', '.join(secondary)}." if secondary else ""
        where = choice["site"] or "no site (every site refused)"
        notes.append(f"{sub.label}: the experiments intervene at {where}, {choice['rule']} (Hooked SR: {cands})."
                     f"{refused}{tail}{sec}")
    return notes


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


__all__ = ["ReportConfig", "build_report", "build_sections", "report_dir"]

"""Closed-loop experiments: the trial engine (:mod:`.engine`: trials, the SQLite trial database, the worker,
executors, the resumable sweep), the registry of the paper's experiments (:mod:`.registry`; one module per experiment
in :mod:`.defs`), running one (:mod:`.run`), their shared tables (:mod:`.tables`) and the study's experiments stage
(:mod:`.study_runner`).

Submodules are imported explicitly (``from eventsae.experiments.engine import runner``) so that
importing the package (as the CLI does) stays cheap.
"""

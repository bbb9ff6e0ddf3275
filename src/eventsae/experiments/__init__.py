"""Closed-loop experiments: trials, the SQLite trial database, executors, the runner, the registry of the paper's
experiments (:mod:`.registry`; one module per experiment in :mod:`.defs`), their shared tables (:mod:`.tables`)
and the study's experiments stage (:mod:`.study_runner`).

Submodules are imported explicitly (``from eventsae.experiments import runner``) so that
importing the package (as the CLI does) stays cheap.
"""

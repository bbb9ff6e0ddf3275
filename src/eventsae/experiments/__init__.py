"""Closed-loop experiments: trials, the SQLite trial database, executors, the runner,
the paper's experiment definitions and the success-prediction probes.

Submodules are imported explicitly (``from eventsae.experiments import runner``) so that
importing the package (as the CLI does) stays cheap.
"""

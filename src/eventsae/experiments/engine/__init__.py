"""The closed-loop trial engine: conditions, batches and results (:mod:`.trials`), the trial database
(:mod:`.db`), the worker that rolls groups of batches out with their interventions (:mod:`.worker`), the executors
that run groups locally or on Ray (:mod:`.executors`), the resumable sweep (:mod:`.runner`) and what it needs from
an env, a policy and an SAE (:mod:`.protocol`).

It knows no experiment: :mod:`eventsae.experiments.registry` and :mod:`eventsae.experiments.defs` plan trials
for it and read its database. Submodules are imported explicitly (``from eventsae.experiments.engine import
runner``).
"""

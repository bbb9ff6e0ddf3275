"""Feature rankings: per-step SAE codes (:mod:`~eventsae.ranking.codes`) and the four rankings of every
alive feature against the events (:mod:`~eventsae.ranking.scoring`).

Submodules are imported explicitly so that importing the package stays cheap.
"""

"""The project's own VLAs: the token and flow models (``token_vla/``, ``flow_vla/``), the pieces they share
(``common.py``), their training (``train.py``) and its shipped recipes (``configs/``).

Importing this package imports no model (:mod:`eventsae.policies` registers both kinds); the registry's kind names
(``token``, ``flow``) and the checkpoint files do not name these modules.
"""

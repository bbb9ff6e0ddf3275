"""Upper bounds on the counts and sizes a user can ask for.

A value past one of these would exhaust memory or disk, or overflow the int64 arithmetic seeds go through
(episode seeds are ``seed_base + i``; demonstration seeds ``seed * 100_003 + ...``), long before anything useful
happened. Config fields use these bounds, so a refused value's message states the largest accepted one.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

MAX_SEED = 2**31 - 1
MAX_EPISODES_PER_TASK = 100_000
MAX_EPISODE_STEPS = 100_000
MAX_BATCH = 4_096
MAX_WINDOW = 512  # ranking window radius w: the event windows hold n_events x (2w + 1) x features values
MAX_D_SAE = 1 << 20  # the paper's largest dictionary is 32,768
MAX_K = 4_096  # top-K features per ranking, BatchTopK's k

Seed = Annotated[int, Field(ge=0, le=MAX_SEED)]  # numpy's generators take no negative seed

__all__ = ["MAX_SEED", "MAX_EPISODES_PER_TASK", "MAX_EPISODE_STEPS", "MAX_BATCH", "MAX_WINDOW", "MAX_D_SAE", "MAX_K", "Seed"]

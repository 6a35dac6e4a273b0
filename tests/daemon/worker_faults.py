"""Learning-process faults for tests: a stand-in for ``learn_once`` that kills the child it
runs in (picklable by name, so a spawned child imports it from here)."""

from __future__ import annotations

import os
from typing import Any

DEATH_EXIT_CODE = 3


def die_in_child(*_args: Any) -> Any:
    """What a child that cannot run the update does: it exits, without a reply."""
    os._exit(DEATH_EXIT_CODE)

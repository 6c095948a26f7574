"""State ids: ``<task>/<demo>/tau<phase>`` (LIBERO tasks have two parts: ``libero_object/3``)."""

from __future__ import annotations

import re

_LIBERO_STATE = re.compile(r"^(libero_[A-Za-z0-9_.]+/\d+)/")


def state_task(state_id: str) -> str:
    """The task of a state id: its part before the first "/", two parts for LIBERO.

    ``lift/demo_0/tau0.5`` -> ``lift``; ``libero_object/3/demo_0/tau0.5`` -> ``libero_object/3``.
    """
    match = _LIBERO_STATE.match(state_id)
    return match.group(1) if match else state_id.split("/", 1)[0]


def row_task(row: dict) -> str:
    """A row's task: its ``task`` field, else its ``state_id``'s task (``state_task``)."""
    return row.get("task") or state_task(str(row["state_id"]))


__all__ = ["row_task", "state_task"]

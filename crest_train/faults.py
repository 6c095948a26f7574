"""Fault injection for tests: ``kill -9`` of this process at a named point of a run.

With the environment variable ``CREST_TRAIN_FAULT="<name>:<n>"`` set, the ``n``-th call of
:func:`point` with ``name`` in this process sends ``SIGKILL`` to the process itself (nothing
is flushed or cleaned up: that is the point). Without the variable every point is inert (a
string comparison against None); the variable is read once, when this module is imported.
``tests/app/test_fault_injection.py`` kills a run at points drawn from these, resumes it and
checks it ends where an uninterrupted run does.

The points (names are stable; counts are per process, so a resumed run counts afresh):

- ``demos.saved``: ``datasets.prepare.prepare_demos``, a scripted demo file just written.
- ``verify.state``: after each candidate state's verdict, in the run's process
  (``states.candidates.verify``, or ``audit.phases.verified_set_on`` as a pooled round
  comes back; every run verifies its audit split, then its train split, again).
- ``bc.step``: ``policies.bc.train_bc``, after an optimizer step of a base policy's BC.
- ``finetune.step``: the same loop when a stage fine-tunes (``stage`` ends "fine-tuning").
- ``collect.episode``: ``algos.resets.ResetStage.collect``, after each episode (kept or not),
  in the run's process.

Env workers (``audit.executor``) never fire a point (``disable``, called as a worker starts):
the points count the run's own progress, which the run's process sees.
- ``stage.saved``: ``app.Runner._stage_task``, a stage's ``.data.npz`` and ``.budget.json``
  written, its checkpoint not yet.
- ``checkpoint.written``: ``policies.checkpoint.atomic_dir``, the temporary directory written
  and fsynced, not yet renamed (a kill leaves a ``.<name>.partial-<pid>-<hex>`` sibling).
- ``audit.batch``: ``audit.auditor.run_and_record``, after a full batch's rows are appended.
- ``report.write``: ``audit.report.build_report``, ``metrics.json`` written, ``report.md``
  not yet.
"""

from __future__ import annotations

import os
import signal

ENV_VAR = "CREST_TRAIN_FAULT"


def _parse(value: str | None) -> tuple[str, int] | None:
    """``"<name>:<n>"`` -> (name, n); None when unset or empty.

    Raises:
        ValueError: not ``<name>:<n>`` with n >= 1 (names the variable).
    """
    if not value:
        return None
    name, _, count = value.rpartition(":")
    if not name or not count.isdigit() or int(count) < 1:
        raise ValueError(f"{ENV_VAR}={value!r}: expected '<point name>:<n>' with n >= 1")
    return name, int(count)


_TARGET = _parse(os.environ.get(ENV_VAR))
_calls = 0


def disable() -> None:
    """Make every point inert in this process (an env worker's)."""
    global _TARGET
    _TARGET = None


def point(name: str) -> None:
    """A named fault point: kill this process here on the configured call (else nothing)."""
    global _calls
    if _TARGET is None or name != _TARGET[0]:
        return
    _calls += 1
    if _calls == _TARGET[1]:
        os.kill(os.getpid(), signal.SIGKILL)

"""The errors a user sees as one line (the CLI prints ``crest_train: <message>`` and exits 2).

Configuration values are checked in ``crest_train.config`` and raise ``ValueError`` starting
``config error: <field>:``; everything a run reads from outside (a demo file, a checkpoint, a
remote policy's answer) raises :class:`InputError` naming the file, field or option.
"""

from __future__ import annotations


class InputError(ValueError):
    """A user input (a file, a field, a policy) the run cannot use; the CLI prints one line."""


class NonFiniteLossError(InputError):
    """Training met a NaN or infinite loss (BC or a fine-tuning stage); the CLI prints one line.

    The message names the stage and the step; the training stops before the optimizer applies
    that step, so nothing trained on it is saved.
    """

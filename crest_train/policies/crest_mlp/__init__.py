"""``crest_mlp``: a small MLP behaviour-cloning policy registered as a LeRobot policy type.

Importing this package imports LeRobot (slow) and registers the ``crest_mlp`` type with
``PreTrainedConfig``; LeRobot's own factories then resolve the modeling and processor modules by
naming convention (``configuration_*`` -> ``modeling_*`` / ``processor_*``).
"""

from crest_train.policies.crest_mlp.configuration_crest_mlp import CrestMLPConfig

__all__ = ["CrestMLPConfig"]

"""LeRobot plugin: importing it registers crest_train's ``crest_mlp`` policy type.

LeRobot's scripts call ``register_third_party_plugins()``, which imports every installed
distribution named ``lerobot_policy_*`` by that name; importing
``crest_train.policies.crest_mlp`` runs ``PreTrainedConfig.register_subclass("crest_mlp")``, and
LeRobot's factories then find the modeling and processor modules next to the config by name.
"""

from crest_train.policies.crest_mlp import CrestMLPConfig

__all__ = ["CrestMLPConfig"]

"""LeRobot plugin: registers crest_train's ``crest_mlp`` policy type and ``crest`` env type.

LeRobot's scripts call ``register_third_party_plugins()``, which imports every installed
distribution named ``lerobot_policy_*`` by that name; importing
``crest_train.policies.crest_mlp`` runs ``PreTrainedConfig.register_subclass("crest_mlp")``, and
LeRobot's factories then find the modeling and processor modules next to the config by name.
Importing ``env_config`` runs ``EnvConfig.register_subclass("crest")``, so
``lerobot-eval --env.type=crest --env.task=lift`` evaluates on our tasks (``env_config``).
"""

from crest_train.policies.crest_mlp import CrestMLPConfig
from lerobot_policy_crest_mlp.env_config import CrestEnvConfig

__all__ = ["CrestEnvConfig", "CrestMLPConfig"]

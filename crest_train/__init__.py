"""crest_train: audit robot policies with CREST and harden them from CREST resets.

Importing the package registers the built-in tasks' gymnasium ids (:data:`GYM_IDS`, e.g.
``gymnasium.make("crest_train/Lift-v0")``) with string entry points, so it imports neither
robosuite, MuJoCo nor gymnasium itself: the ids are registered now if gymnasium is already
imported, else the moment it is (a one-shot import hook), which costs ``import crest_train``
nothing. The env is built, and the simulator imported, by ``gymnasium.make``.
"""

import os as _os
import sys as _sys

# One BLAS/OpenMP thread per process: multithreaded OpenBLAS made a robosuite step ~17x slower
# on the 2-core machines this runs on. Set before numpy is imported; users can still override.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

__version__ = "0.1.0"

GYM_IDS: dict[str, str] = {
    "door": "crest_train/Door-v0",
    "lift": "crest_train/Lift-v0",
    "pick_place_can": "crest_train/PickPlaceCan-v0",
    "stack": "crest_train/Stack-v0",
}
"""Task name -> gymnasium id: each task plugin's ``Task.gym_id``, written out so that registering
needs no task module (a test checks it against the plugins)."""

GYM_ENTRY_POINT = "crest_train.tasks.gym_env:CrestGymEnv"
"""Where gymnasium finds the env class, imported by ``gymnasium.make``."""


def register_gym_envs(ids: dict[str, str] | None = None) -> None:
    """Register the gymnasium ids (task name -> id; default :data:`GYM_IDS`) not yet registered.

    Imports gymnasium, nothing else: the entry point is a string.
    """
    import gymnasium

    for task, gym_id in (GYM_IDS if ids is None else ids).items():
        if gym_id not in gymnasium.registry:
            gymnasium.register(id=gym_id, entry_point=GYM_ENTRY_POINT, kwargs={"task": task})


class _RegisterOnGymnasiumImport:
    """A ``sys.meta_path`` finder that registers the ids right after gymnasium is executed.

    On the import of ``gymnasium`` it removes itself, finds gymnasium's real spec and wraps its
    loader; after the real ``exec_module`` it puts the real loader back on the module and
    registers. A failure to register is a warning: it must not break ``import gymnasium``.
    """

    def find_spec(self, name, path=None, target=None):
        if name != "gymnasium":
            return None
        if self in _sys.meta_path:
            _sys.meta_path.remove(self)
        import importlib.util

        spec = importlib.util.find_spec(name)
        if spec is not None and spec.loader is not None:
            spec.loader = _LoaderThenRegister(spec.loader)
        return spec


class _LoaderThenRegister:
    def __init__(self, loader):
        self.loader = loader

    def __getattr__(self, name):
        return getattr(self.loader, name)

    def create_module(self, spec):
        return self.loader.create_module(spec)

    def exec_module(self, module):
        spec = module.__spec__
        spec.loader = module.__loader__ = self.loader
        self.loader.exec_module(module)
        try:
            register_gym_envs()
        except Exception as err:  # gymnasium itself imported fine: warn, do not break it
            import warnings

            warnings.warn(f"crest_train: gymnasium ids not registered: {err!r}", stacklevel=2)


if "gymnasium" in _sys.modules:
    register_gym_envs()
elif not any(isinstance(f, _RegisterOnGymnasiumImport) for f in _sys.meta_path):
    _sys.meta_path.insert(0, _RegisterOnGymnasiumImport())

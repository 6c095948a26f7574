"""``LeRobotPolicy``: the Policy protocol around any LeRobot ``PreTrainedPolicy`` + processors.

Normalisation lives in LeRobot's pre/post-processors; this adapter owns per-environment
observation histories and action queues so that B environments can start episodes at different
times (LeRobot's ``select_action`` keeps one queue for the whole batch). Whenever any environment
needs a new chunk, the model runs on the whole batch and only the environments that need it
take their chunk: an environment's actions never depend on when the others reset, nor on the
observations of the environments that do not take a chunk (``needs_images`` says which
environments' images the next ``act`` reads; the others may be passed as zeros).
"""

from __future__ import annotations

import hashlib
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from crest_train.policies.base import ObservationBatch
from crest_train.policies.stats import IMAGE_PREFIX, compute_stats, image_keys

STATE_KEY = "observation.state"
ENV_KEY = "observation.environment_state"
ACTION_KEY = "action"
ACTION_LOW, ACTION_HIGH = -1.0, 1.0


def image_tensor(key: str, images) -> Tensor:
    """Env images (B, H, W, 3) uint8 as LeRobot feeds policies: (B, 3, H, W) float32 in [0, 1].

    The same conversion as LeRobot's ``envs.utils.preprocess_observation``.

    Raises:
        ValueError: not (B, H, W, 3) uint8 (names the key).
    """
    arr = np.asarray(images)
    if arr.ndim != 4 or arr.shape[-1] != 3 or arr.dtype != np.uint8:
        raise ValueError(f"{key} must be (B, H, W, 3) uint8, got {arr.shape} {arr.dtype}")
    return torch.from_numpy(np.ascontiguousarray(arr)).permute(0, 3, 1, 2).float() / 255.0


def register_crest_types() -> None:
    """Import our LeRobot policy types so ``PreTrainedConfig`` can resolve them by name."""
    import crest_train.policies.crest_mlp  # noqa: F401


def registered_steps() -> dict[str, type]:
    """LeRobot's registered processor steps (its own, every policy's, ours): name -> class.

    The allow-list of processor step names a checkpoint may use (``checkpoint.check_checkpoint``'s
    ``registry``). Imports ``lerobot.policies.factory`` (which imports every policy's processor
    module, so all of LeRobot's step names are registered) and our policy types.
    """
    import lerobot.policies.factory  # noqa: F401  (registers every LeRobot processor step)
    from lerobot.processor.pipeline import ProcessorStepRegistry

    register_crest_types()
    return dict(ProcessorStepRegistry._registry)


def _is_stats(obj: dict) -> bool:
    return all(isinstance(v, dict) for v in obj.values())


def _features(
    stats: dict[str, dict[str, Any]], image_shapes: dict[str, tuple[int, ...]] | None = None
) -> tuple[dict, dict]:
    """Input (STATE, ENV, VISUAL) and output (ACTION) PolicyFeatures.

    Args:
        stats: ``dataset_stats``; STATE / ENV / ACTION shapes are read off their ``mean``, and
            every ``observation.images.*`` key becomes a VISUAL input.
        image_shapes: Image key -> (3, H, W), the VISUAL feature shape (an image's stats are
            (3, 1, 1) and do not tell H and W).

    Raises:
        ValueError: an image key of ``stats`` has no shape in ``image_shapes``.
    """
    from lerobot.configs import FeatureType, PolicyFeature

    def feature(key: str, kind: FeatureType) -> PolicyFeature:
        return PolicyFeature(type=kind, shape=tuple(np.shape(stats[key]["mean"])))

    image_shapes = image_shapes or {}
    inputs = {STATE_KEY: feature(STATE_KEY, FeatureType.STATE)}
    if ENV_KEY in stats:
        inputs[ENV_KEY] = feature(ENV_KEY, FeatureType.ENV)
    for key in sorted(k for k in stats if k.startswith(IMAGE_PREFIX)):
        if key not in image_shapes:
            raise ValueError(
                f"{key}: image stats need the image shape (3, H, W): pass image_shapes= or "
                "build from a BC data dict"
            )
        shape = tuple(int(d) for d in image_shapes[key])
        inputs[key] = PolicyFeature(type=FeatureType.VISUAL, shape=shape)
    return inputs, {ACTION_KEY: feature(ACTION_KEY, FeatureType.ACTION)}


def data_image_shapes(data: dict[str, np.ndarray]) -> dict[str, tuple[int, int, int]]:
    """Image key -> VISUAL feature shape (3, H, W) of a BC data dict's uint8 (N, H, W, 3) images."""
    return {k: (3, *data[k].shape[1:3]) for k in image_keys(data)}


def _with_env_normalisation(mapping: dict) -> dict:
    """The mapping with an ``ENV`` entry (same mode as ``STATE``) if it lacks one."""
    from lerobot.configs import NormalizationMode

    mapping = dict(mapping)
    mapping.setdefault("ENV", mapping.get("STATE", NormalizationMode.MEAN_STD))
    return mapping


def make_lerobot_config(
    policy_type: str,
    stats: dict,
    device: str = "cpu",
    image_shapes: dict[str, tuple[int, ...]] | None = None,
    **overrides,
):
    """A LeRobot config of ``policy_type`` for our features, buildable offline.

    Inputs are ``observation.state``, ``observation.environment_state`` when ``stats`` has it,
    and a VISUAL (3, H, W) feature per ``observation.images.*`` key of ``stats`` (its shape from
    ``image_shapes``). Forces ``pretrained_backbone_weights=None`` (no ImageNet download) and
    ``push_to_hub=False`` where the config has them, and adds ``ENV`` to
    ``normalization_mapping`` when missing.
    """
    from lerobot.configs import PreTrainedConfig

    register_crest_types()
    known = PreTrainedConfig.get_known_choices()
    if policy_type not in known:
        raise ValueError(f"unknown LeRobot policy type {policy_type!r}; known: {sorted(known)}")
    cls = PreTrainedConfig.get_choice_class(policy_type)
    fields = cls.__dataclass_fields__
    for name, value in (("pretrained_backbone_weights", None), ("push_to_hub", False)):
        if name in fields:
            overrides.setdefault(name, value)
    inputs, outputs = _features(stats, image_shapes)
    cfg = cls(input_features=inputs, output_features=outputs, device=device, **overrides)
    cfg.normalization_mapping = _with_env_normalisation(cfg.normalization_mapping)
    return cfg


class LeRobotPolicy:
    """A LeRobot policy acting on batches of numpy observations from B environments.

    Attributes:
        model: The LeRobot ``PreTrainedPolicy`` (consumes normalised tensors).
        preprocessor: LeRobot pipeline: raw observation dict -> normalised tensors on device.
        postprocessor: LeRobot pipeline: normalised actions -> raw actions on cpu.
    """

    def __init__(self, model, preprocessor, postprocessor):
        self.model = model
        self.preprocessor = preprocessor
        self.postprocessor = postprocessor
        self.model.eval()
        self.reset(1)

    # construction / persistence -------------------------------------------------------------

    @classmethod
    def from_config(
        cls,
        policy_type: str,
        stats_or_data: dict,
        *,
        seed: int = 0,
        device: str = "cpu",
        image_shapes: dict[str, tuple[int, ...]] | None = None,
        **config_overrides: Any,
    ) -> LeRobotPolicy:
        """A freshly initialised policy, built offline.

        Args:
            policy_type: A registered LeRobot type (``crest_mlp``, ``act``, ``diffusion``, ...).
            stats_or_data: LeRobot ``dataset_stats`` (key -> {"mean", "std", ...}) or a BC data
                dict, from which ``compute_stats`` derives them. A data dict's images
                (``observation.images.<camera>``, uint8 (N, H, W, 3)) become VISUAL inputs of
                shape (3, H, W) with per-channel (3, 1, 1) stats in [0, 1] units.
            seed: Seed of the weight initialisation (global torch RNG is restored afterwards).
            device: Torch device of model and processors.
            image_shapes: Image key -> (3, H, W); needed only when ``stats_or_data`` is stats
                with image keys.
            **config_overrides: Fields of the policy's config class (e.g. ``chunk_size=20``).
        """
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        if _is_stats(stats_or_data):
            stats = stats_or_data
        else:
            stats = compute_stats(stats_or_data)
            image_shapes = {**data_image_shapes(stats_or_data), **(image_shapes or {})}
        cfg = make_lerobot_config(
            policy_type, stats, device=device, image_shapes=image_shapes, **config_overrides
        )
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            model = get_policy_class(cfg.type)(cfg).to(device)
        pre, post = make_pre_post_processors(cfg, dataset_stats=stats)
        return cls(model, pre, post)

    @classmethod
    def from_pretrained(
        cls, path: str | Path, device: str | None = None, *, trust_processor_code: bool = False
    ) -> LeRobotPolicy:
        """Load a directory written by ``save`` (or by LeRobot's own training script).

        The directory is checked first (``checkpoint.check_checkpoint``: files present, headers
        sound, every processor step a registered one) before LeRobot reads any of it.

        Args:
            path: the checkpoint directory (local; a Hub id is not loaded).
            device: torch device of model and processors (None: the checkpoint's).
            trust_processor_code: let the processor files name steps by ``"class"`` import
                path, which LeRobot imports and calls with the file's arguments: code from the
                checkpoint runs. Off by default.

        Raises:
            CheckpointError: incomplete or corrupt directory (one line naming the file).
            UntrustedCodeError: a processor step names code to import and trust was not given.
        """
        from crest_train.policies.checkpoint import check_checkpoint

        check_checkpoint(path, trust_processor_code=trust_processor_code)  # before LeRobot
        from lerobot.configs import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        check_checkpoint(
            path, trust_processor_code=trust_processor_code, registry=registered_steps()
        )
        cfg = PreTrainedConfig.from_pretrained(path)
        overrides = {}
        if device is not None:
            cfg.device = device
            overrides = {"device_processor": {"device": device}}
        model = get_policy_class(cfg.type).from_pretrained(path, config=cfg)
        pre, post = make_pre_post_processors(
            cfg, pretrained_path=str(path), preprocessor_overrides=overrides
        )
        return cls(model, pre, post)

    def save(self, path: str | Path, extra_files: dict[str, str | bytes] | None = None) -> Path:
        """Write config.json, model.safetensors and both processors' files into ``path``.

        Atomic (``checkpoint.atomic_dir``): written into a temporary sibling and renamed into
        place, replacing any old ``path``; a killed save leaves no partial ``path``.

        Args:
            path: the checkpoint directory.
            extra_files: file name -> text or bytes written into the directory before the
                rename (e.g. ``render.json``), so they are part of the same atomic write.
        """
        from crest_train.policies.checkpoint import atomic_dir, write_files

        path = Path(path)
        with atomic_dir(path) as tmp:
            self.model.save_pretrained(tmp)
            self.preprocessor.save_pretrained(tmp)
            self.postprocessor.save_pretrained(tmp)
            write_files(tmp, extra_files)
        return path

    def set_stats(self, stats: dict[str, dict[str, Any]]) -> None:
        """Replace the normalisation statistics of both processors."""
        from lerobot.processor.normalize_processor import hotswap_stats

        self.preprocessor = hotswap_stats(self.preprocessor, stats)
        self.postprocessor = hotswap_stats(self.postprocessor, stats)

    # properties -------------------------------------------------------------------------------

    @property
    def config(self):
        """The LeRobot ``PreTrainedConfig``."""
        return self.model.config

    @property
    def n_action_steps(self) -> int:
        """Actions executed per predicted chunk (1 without chunking)."""
        return int(getattr(self.config, "n_action_steps", 1) or 1)

    @property
    def n_obs_steps(self) -> int:
        """Observation frames the model conditions on."""
        return int(self.config.n_obs_steps)

    @property
    def policy_id(self) -> str:
        """``<type>-<sha256 of weights and normalisation stats, 12 hex>``."""
        digest = hashlib.sha256()
        for name, tensor in sorted(self.model.state_dict().items()):
            digest.update(name.encode())
            digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
        for name, tensor in sorted(self._stats_tensors().items()):
            digest.update(name.encode())
            digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
        return f"{self.config.type}-{digest.hexdigest()[:12]}"

    def _stats_tensors(self) -> dict[str, Tensor]:
        out = {}
        for i, step in enumerate(self.preprocessor.steps):
            for key, stats in getattr(step, "_tensor_stats", {}).items():
                out.update({f"{i}/{key}/{s}": t for s, t in stats.items()})
        return out

    # acting -----------------------------------------------------------------------------------

    def reset(self, n_envs: int = 1) -> None:
        """Start ``n_envs`` fresh episodes: clear every history and action queue."""
        self.n_envs = n_envs
        self.model.reset()
        self._history: list[deque] = [deque(maxlen=self.n_obs_steps) for _ in range(n_envs)]
        self._queues: list[deque] = [deque() for _ in range(n_envs)]

    def reset_envs(self, env_ids: list[int] | np.ndarray) -> None:
        """Start fresh episodes in some environments only; the others continue."""
        for i in np.asarray(env_ids, dtype=int).reshape(-1):
            self._history[i].clear()
            self._queues[i].clear()

    def needs_images(self) -> np.ndarray:
        """Whether the next ``act`` reads each environment's images: bool (n_envs,).

        All False for a model without VISUAL inputs; all True for one with VISUAL inputs and
        ``n_obs_steps > 1`` (every frame enters the image history); otherwise True exactly where
        the environment's action queue is empty (it takes a new chunk). Where False, ``act``
        may be given zero images for that environment: its actions come from its queue, the
        other rows' chunks never depend on its row (no batch-coupled layers in eval), and the
        one-frame history that holds the zero frame is overwritten before it is read.
        """
        if not self._image_keys():
            return np.zeros(self.n_envs, dtype=bool)
        if self.n_obs_steps > 1:
            return np.ones(self.n_envs, dtype=bool)
        return np.array([not q for q in self._queues], dtype=bool)

    def act(self, obs: ObservationBatch) -> np.ndarray:
        """One action per environment.

        Args:
            obs: Feature name -> float32 (B, D) with B == ``n_envs`` (images: uint8
                (B, H, W, 3), top row first; zeros allowed where ``needs_images()`` is False);
                keys other than the model's input features are ignored.

        Returns:
            float32 (B, A) actions clipped to [-1, 1].
        """
        normed = self._normalise(obs)
        self._push_history(normed)
        if any(not q for q in self._queues):
            chunk = self.predict_chunk_normalised(self._stacked_history())
            for i, queue in enumerate(self._queues):
                if not queue:
                    queue.extend(chunk[i])
        return np.stack([q.popleft() for q in self._queues])

    def predict_chunk_normalised(self, batch: dict[str, Tensor]) -> np.ndarray:
        """Raw actions (B, n_action_steps, A), clipped, for already-normalised observations."""
        with torch.no_grad():
            chunk = self.model.predict_action_chunk(batch)[:, : self.n_action_steps]
            actions = self.postprocessor(chunk)
        actions = actions.detach().cpu().numpy().astype(np.float32)
        return np.clip(actions, ACTION_LOW, ACTION_HIGH)

    def _normalise(self, obs: ObservationBatch) -> dict[str, Tensor]:
        keys = list(self.config.input_features)
        missing = [k for k in keys if k not in obs]
        if missing:
            raise KeyError(f"observation lacks {missing}; policy inputs are {keys}")
        images = self._image_keys()
        batch = {
            k: image_tensor(k, obs[k])
            if k in images
            else torch.as_tensor(np.asarray(obs[k], np.float32))
            for k in keys
        }
        sizes = {k: tuple(v.shape) for k, v in batch.items()}
        bad = [
            k
            for k, v in batch.items()
            if v.shape[0] != self.n_envs or v.ndim != (4 if k in images else 2)
        ]
        if bad:
            raise ValueError(
                f"expected (n_envs={self.n_envs}, D) per state key and (n_envs, H, W, 3) uint8 "
                f"per image key, got {sizes}"
            )
        with torch.no_grad():
            out = self.preprocessor(batch)
        return {k: out[k] for k in keys}

    def _image_keys(self) -> frozenset[str]:
        """The model's image input features (LeRobot ``FeatureType.VISUAL``)."""
        from lerobot.configs import FeatureType

        return frozenset(
            k for k, f in self.config.input_features.items() if f.type is FeatureType.VISUAL
        )

    def _push_history(self, normed: dict[str, Tensor]) -> None:
        for i, hist in enumerate(self._history):
            frame = {k: v[i] for k, v in normed.items()}
            while len(hist) < hist.maxlen - 1:
                hist.append(frame)
            hist.append(frame)

    def _stacked_history(self) -> dict[str, Tensor]:
        """(B, D) per key for single-frame models, else (B, n_obs_steps, D)."""
        keys = self._history[0][0].keys()
        if self.n_obs_steps == 1:
            return {k: torch.stack([h[-1][k] for h in self._history]) for k in keys}
        return {
            k: torch.stack([torch.stack([f[k] for f in h]) for h in self._history]) for k in keys
        }

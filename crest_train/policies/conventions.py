"""Observation conventions: how env observations are shown to a policy trained elsewhere.

A convention is the contract between a policy and the simulator it was trained and evaluated
with: which cameras it reads and at what size, under which keys, turned which way, the layout
of its proprioceptive state, whether it reads the task's language, how many settle steps the
eval takes after a reset and how many policy steps an episode may take. ``CONVENTIONS`` holds
three (``Convention``):

* ``crest``: our observations as they are (``SimEnv.observation()``): ``observation.state``
  float32 (9,) = EEF position (3, metres), EEF quaternion xyzw (4), gripper finger qpos (2,
  metres); ``observation.environment_state`` (task object dims); with cameras
  ``observation.images.<camera>`` uint8 (H, W, 3) top row first. No settle steps of its own,
  the task's own horizon.
* ``lerobot_libero``: what a LeRobot policy sees in LeRobot's LIBERO env (``lerobot.envs.libero``
  + ``envs.utils.preprocess_observation`` + ``processor.env_processor.LiberoProcessorStep``):
  ``observation.images.image`` (agentview) and ``observation.images.image2`` (wrist), 256x256
  by default (LeRobot's HuggingFaceVLA/libero data; its ``LiberoEnv`` *config* renders 360 unless
  told otherwise, so a checkpoint's own image shape wins), turned 180 degrees
  (``LiberoProcessorStep`` flips H and W of robosuite's raw OpenGL frame, which is bottom row
  first: ``raw[::-1, ::-1]``; ours is ``raw[::-1]``, so LeRobot's image is ours mirrored left to
  right, ``img[:, ::-1]``); ``observation.state`` float32 (8,) = EEF position (3), EEF
  axis-angle (3, radians; ``lerobot_quat2axisangle``), gripper qpos (2); no environment state;
  ``task`` = the language instruction (LeRobot's eval passes ``task_description`` to every
  policy's preprocessor; VLA tokenizers read it, ACT / diffusion ignore it). 10 settle steps of
  ``[0, 0, 0, 0, 0, 0, -1]`` after every reset (``LiberoEnv.num_steps_wait``), then at most
  ``TASK_SUITE_MAX_STEPS[suite]`` policy steps (spatial / object 280, goal 300, libero_10 520,
  libero_90 400; LeRobot's default for any other LIBERO suite is 500).
* ``openvla_oft``: the body OpenVLA-OFT's LIBERO eval builds (``run_libero_eval
  .prepare_observation``): ``full_image`` / ``wrist_image`` uint8 (H, W, 3) turned 180 degrees
  like LeRobot's (``remote.oft_image``), rendered at OFT's ``env_img_res`` 256 (OFT resizes to
  224 with a JPEG round trip and Lanczos, server-side for non-224 inputs), ``state`` float64
  (8,) (robosuite's float64 ``quat2axisangle``: ``remote.libero_state``) and ``instruction``.
  Same settle steps; OFT's ``TASK_MAX_STEPS`` (spatial 220, object 280, goal 300, libero_10
  520, libero_90 400). ``OpenVLAOFTRemotePolicy`` builds this body itself from our keys, so
  ``ConventionPolicy`` leaves it alone (``Convention.wraps`` is False).

Settle steps: our ``LiberoEnv.reset`` already ends with OFT's 10 settle steps of the same
action, which are LeRobot's too (same count, same action); the numbers are here so a runner can
check or apply them for other envs. Step limits count policy steps only (settle steps excluded)
in both LeRobot's and OFT's evals.

The EEF "orientation" of both 8-D states is robosuite 1.4's ``robot0_eef_quat``: the quaternion
of the hand *body* (``robot0_right_hand``), which is the grip site's frame (``env.eef_mat()``)
turned -90 degrees about the site's z axis (a fixed offset of the Panda gripper mount); LeRobot
and OFT both use it as is.

Auto-detection (``detect``) reads a checkpoint's ``input_features`` (its ``config.json``;
``checkpoint_input_features`` reads it without torch or LeRobot): a convention matches when it
provides every input feature (key and shape); exactly one match names the convention, several
(features that do not tell them apart, e.g. none) give ``None``, none raise an ``InputError``
naming the first feature the closest convention cannot provide.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from crest_train.envs.libero_eval import NUM_SETTLE_STEPS, SETTLE_ACTION, is_libero_task
from crest_train.envs.libero_eval import TASK_MAX_STEPS as OFT_TASK_MAX_STEPS
from crest_train.errors import InputError
from crest_train.policies.base import ObservationBatch
from crest_train.registry import Registry

STATE_KEY = "observation.state"
ENV_STATE_KEY = "observation.environment_state"
IMAGE_PREFIX = "observation.images."
OUR_CAMERAS = ("agentview", "wrist")
"""The cameras the LIBERO conventions read, by our names (``wrist`` = ``robot0_eye_in_hand``)."""

LEROBOT_IMAGE_KEYS = {
    "agentview": "observation.images.image",
    "wrist": "observation.images.image2",
}
"""Our camera -> LeRobot LIBERO's image key (``LiberoEnv.camera_name_mapping`` defaults)."""
LEROBOT_IMAGE_SIZE = 256
"""Side of LeRobot's LIBERO training images (HuggingFaceVLA/libero), pixels."""
LEROBOT_TASK_SUITE_MAX_STEPS: dict[str, int] = {
    "libero_spatial": 280,
    "libero_object": 280,
    "libero_goal": 300,
    "libero_10": 520,
    "libero_90": 400,
}
"""LeRobot's ``envs.libero.TASK_SUITE_MAX_STEPS`` (policy steps; settle steps excluded)."""
LEROBOT_DEFAULT_MAX_STEPS = 500
"""LeRobot's limit for a LIBERO suite missing from its table (``default_steps``)."""
LEROBOT_TASK_KEY = "task"
"""The key of the language instruction in LeRobot's observation batches."""
LEROBOT_STATE_NAMES = [
    "eef_pos_x",
    "eef_pos_y",
    "eef_pos_z",
    "eef_axisangle_x",
    "eef_axisangle_y",
    "eef_axisangle_z",
    "gripper_qpos_0",
    "gripper_qpos_1",
]
"""Names of the 8 ``observation.state`` values of ``lerobot_libero`` (dataset exports)."""

OFT_IMAGE_KEYS = {"agentview": "full_image", "wrist": "wrist_image"}
"""Our camera -> OpenVLA-OFT's body key."""
OFT_ENV_IMAGE_SIZE = 256
"""OFT's ``env_img_res``: the side LIBERO renders at in OFT's eval (resized to 224 after)."""

_NEAR_ZERO_SIN = 1e-10
"""LeRobot's ``_quat2axisangle`` threshold on ``sqrt(1 - w**2)``: at or below it, zeros."""


# ---------------------------------------------------------------------------------------------
# pure maps (unit-tested)


def lerobot_quat2axisangle(quat: np.ndarray, use_torch: bool | None = None) -> np.ndarray:
    """LeRobot's ``LiberoProcessorStep._quat2axisangle``: axis * angle, radians.

    Quaternions are (x, y, z, w) (robosuite's ``robot0_eef_quat`` order). Computed in float32
    as LeRobot does (it casts the quaternion to float32 first): ``w`` clipped to [-1, 1],
    ``den = sqrt(max(1 - w**2, 0))``, angle ``2 acos(w)`` in [0, 2 pi] (no sign
    canonicalisation: ``q`` and ``-q`` give different vectors), axis ``xyz / den``; where
    ``den <= 1e-10`` (a zero rotation, ``w = +-1``) the result is zeros.

    With torch (the default when it imports) the same torch float32 ops run, so the result is
    bitwise LeRobot's on this machine: torch's float32 ``sqrt`` / ``acos`` are not correctly
    rounded (on an AVX2 CPU a quarter of ``sqrt`` results differ from IEEE's by 1 ulp), so a
    numpy port (``use_torch=False``) differs from LeRobot by up to ~1 ulp of the angle
    (1.4e-6 rad measured over 2e5 random unit quaternions).

    Args:
        quat: float (..., 4) quaternions xyzw (unit; not renormalised).
        use_torch: compute with torch (None: when importable).

    Returns:
        float32 (..., 3).
    """
    q = np.asarray(quat, dtype=np.float32)
    if q.shape[-1:] != (4,):
        raise ValueError(f"quaternions must be (..., 4) xyzw, got shape {q.shape}")
    if use_torch is not False:
        try:
            import torch
        except ImportError:
            if use_torch:
                raise
        else:
            return _torch_quat2axisangle(torch, q.reshape(-1, 4)).reshape(*q.shape[:-1], 3)
    w = np.clip(q[..., 3], np.float32(-1.0), np.float32(1.0))
    den = np.sqrt(np.maximum(np.float32(1.0) - w * w, np.float32(0.0)))
    mask = den > _NEAR_ZERO_SIN
    safe = np.where(mask, den, np.float32(1.0))
    angle = np.float32(2.0) * np.arccos(w)
    out = (q[..., :3] / safe[..., None]) * angle[..., None]
    return np.where(mask[..., None], out, np.float32(0.0)).astype(np.float32)


def _torch_quat2axisangle(torch, q: np.ndarray) -> np.ndarray:
    """LeRobot's ops on (B, 4) float32, as written in ``LiberoProcessorStep``."""
    quat = torch.from_numpy(np.ascontiguousarray(q))
    w = quat[:, 3].clamp(-1.0, 1.0)
    den = torch.sqrt(torch.clamp(1.0 - w * w, min=0.0))
    result = torch.zeros((quat.shape[0], 3), dtype=torch.float32)
    mask = den > _NEAR_ZERO_SIN
    if mask.any():
        angle = 2.0 * torch.acos(w[mask])
        axis = quat[mask, :3] / den[mask].unsqueeze(1)
        result[mask] = axis * angle.unsqueeze(1)
    return result.numpy()


def lerobot_state(state: np.ndarray) -> np.ndarray:
    """LeRobot LIBERO's 8-D ``observation.state`` from our 9-D ``observation.state`` rows.

    Args:
        state: float (..., >= 9): EEF position (3, metres), EEF quaternion xyzw (4), gripper
            finger qpos (2, metres) (``envs.spec.ROBOT_STATE_KEYS``).

    Returns:
        float32 (..., 8): position (3), axis-angle (3, radians, ``lerobot_quat2axisangle``),
        gripper qpos (2); bitwise LeRobot's ``torch.cat(...).float()`` for position and gripper.
    """
    state = np.asarray(state)
    if state.shape[-1] < 9:
        raise ValueError(
            f"{STATE_KEY} needs >= 9 values (pos, quat xyzw, 2 gripper), got shape {state.shape}"
        )
    s32 = state.astype(np.float32)
    return np.concatenate(
        [s32[..., :3], lerobot_quat2axisangle(s32[..., 3:7]), s32[..., 7:9]], axis=-1
    )


def turned(images: np.ndarray) -> np.ndarray:
    """Our top-row-first images as LeRobot's and OFT's LIBERO evals show them (180-degree turn).

    Both flip robosuite's raw OpenGL frame ``raw`` (bottom row first) in height and width,
    ``raw[::-1, ::-1]``; ours are ``raw[::-1]``, so theirs are ours mirrored left to right. The
    map is its own inverse.

    Args:
        images: uint8 (..., H, W, 3), top row first (a batch (B, H, W, 3) or one image).

    Returns:
        uint8 (..., H, W, 3), C-contiguous.
    """
    images = np.asarray(images)
    if images.ndim < 3 or images.shape[-1] != 3:
        raise ValueError(f"images must be (..., H, W, 3), got shape {images.shape}")
    return np.ascontiguousarray(images[..., :, ::-1, :])


def lerobot_visual(images: np.ndarray) -> np.ndarray:
    """HWC uint8 images as LeRobot's policies consume them (``preprocess_observation``).

    Args:
        images: uint8 (B, H, W, 3).

    Returns:
        float32 (B, 3, H, W) in [0, 1] (``/ 255``), C-contiguous.
    """
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise ValueError(f"images must be (B, H, W, 3) uint8, got {images.shape} {images.dtype}")
    out = np.ascontiguousarray(images.transpose(0, 3, 1, 2)).astype(np.float32)
    out /= np.float32(255.0)
    return out


def _instructions(instruction: str | Sequence[str] | None, n: int) -> np.ndarray:
    """(n,) object array of strings: one instruction for all rows, or one per row."""
    if instruction is None or isinstance(instruction, str):
        return np.array([instruction or ""] * n, dtype=object)
    out = np.array([str(t) for t in instruction], dtype=object)
    if out.shape != (n,):
        raise ValueError(f"{len(out)} instructions for a batch of {n}")
    return out


def _batch_size(obs: Mapping[str, np.ndarray]) -> int:
    for value in obs.values():
        return int(np.shape(value)[0])
    return 0


# ---------------------------------------------------------------------------------------------
# conventions


@dataclass(frozen=True)
class FeatureRule:
    """One input feature a convention provides.

    Attributes:
        key: the policy-side key.
        kind: LeRobot ``FeatureType`` name (``STATE``, ``ENV``, ``VISUAL``).
        dim: the 1-D size it must have (None: any; images are checked as 3-channel).
    """

    key: str
    kind: str
    dim: int | None = None


@dataclass(frozen=True)
class Convention:
    """A named observation convention (see the module docstring).

    Attributes:
        name: registry name.
        image_keys: our camera -> the policy's image key (``crest``: empty; its keys are ours).
        image_size: default side of the square images, pixels (None: the task's default).
        state_dim: size of the policy's proprioceptive state.
        settle_steps: steps of ``settle_action`` the convention's eval takes after each reset.
        settle_action: the settle action (7,), OSC_POSE delta + gripper (-1 open).
        step_limits: LIBERO suite -> policy-step limit (settle steps excluded).
        default_step_limit: limit of a LIBERO suite missing from ``step_limits`` (0: none).
        language_key: the key of the instruction in the mapped batch (None: not carried).
        wraps: whether ``ConventionPolicy`` maps observations (False: identity, or the policy
            client maps them itself, as ``OpenVLAOFTRemotePolicy`` does).
        rules: the input features it provides (auto-detection); ``crest`` also accepts any
            ``observation.images.<camera>`` other than LeRobot's ``image`` / ``image2``.
        mapper: ``(obs, instruction) -> policy batch``.
    """

    name: str
    image_keys: dict[str, str]
    image_size: int | None
    state_dim: int
    settle_steps: int = 0
    settle_action: tuple[float, ...] = tuple(float(v) for v in SETTLE_ACTION)
    step_limits: dict[str, int] = field(default_factory=dict)
    default_step_limit: int = 0
    language_key: str | None = None
    wraps: bool = True
    rules: tuple[FeatureRule, ...] = ()
    mapper: Callable[[ObservationBatch, Any], dict] | None = None

    @property
    def cameras(self) -> tuple[str, ...]:
        """The cameras it reads by default (our names), in its image-key order."""
        return tuple(self.image_keys)

    @property
    def carries_language(self) -> bool:
        """Whether the policy batch holds the task's language instruction."""
        return self.language_key is not None

    def step_limit(self, task: str) -> int:
        """Policy steps per episode its eval allows on ``task`` (0: the task's own horizon).

        Args:
            task: a task name (``libero_object/3``; non-LIBERO tasks give 0).
        """
        if not self.step_limits or not is_libero_task(task):
            return 0
        suite = task.split("/", 1)[0]
        return int(self.step_limits.get(suite, self.default_step_limit))

    def map(
        self, obs: ObservationBatch, instruction: str | Sequence[str] | None = None
    ) -> dict[str, Any]:
        """The policy's input batch from a batch of env observations.

        Args:
            obs: our keys -> arrays with a leading batch (or time) axis: ``observation.state``
                (B, 9), images (B, H, W, 3) uint8 top row first, ...
            instruction: the task's language, one for the batch or one per row (ignored by
                conventions that carry none).

        Returns:
            the policy's keys -> arrays (B, ...); see the module docstring for each convention.

        Raises:
            KeyError: ``observation.state`` is missing where the convention needs it.
        """
        if self.mapper is None:
            return dict(obs)
        return self.mapper(obs, instruction)

    def feature_problem(self, key: str, feature: Mapping[str, Any]) -> str | None:
        """Why this convention cannot provide input feature ``key`` (None: it can)."""
        shape = feature.get("shape")
        for rule in self.rules:
            if rule.key != key:
                continue
            if rule.kind == "VISUAL":
                return _image_problem(shape)
            if shape is not None and rule.dim is not None and tuple(shape) != (rule.dim,):
                return f"has shape {list(shape)}, {self.name} gives ({rule.dim},)"
            return None
        if self.name == "crest" and key.startswith(IMAGE_PREFIX):
            camera = key[len(IMAGE_PREFIX) :]
            if camera and camera not in ("image", "image2"):
                return _image_problem(shape)
        return f"is not an input {self.name} gives"


def _image_problem(shape) -> str | None:
    if shape is None:
        return None
    if len(shape) != 3 or 3 not in (shape[0], shape[-1]):
        return f"has shape {list(shape)}, not an RGB image (3, H, W)"
    return None


def _map_lerobot(obs: ObservationBatch, instruction) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for camera, key in LEROBOT_IMAGE_KEYS.items():
        ours = IMAGE_PREFIX + camera
        if ours in obs:
            out[key] = turned(obs[ours])
    out[STATE_KEY] = lerobot_state(obs[STATE_KEY])
    out[LEROBOT_TASK_KEY] = _instructions(instruction, _batch_size(obs))
    return out


def _map_oft(obs: ObservationBatch, instruction) -> dict[str, Any]:
    from crest_train.policies.remote import libero_state

    out: dict[str, Any] = {}
    for camera, key in OFT_IMAGE_KEYS.items():
        ours = IMAGE_PREFIX + camera
        if ours in obs:
            out[key] = turned(obs[ours])
    out["state"] = libero_state(obs[STATE_KEY])
    out["instruction"] = _instructions(instruction, _batch_size(obs))
    return out


CONVENTIONS: Registry[Convention] = Registry("observation convention")
"""Name -> ``Convention``: ``crest``, ``lerobot_libero``, ``openvla_oft``."""

CONVENTIONS.register(
    "crest",
    Convention(
        name="crest",
        image_keys={},
        image_size=None,
        state_dim=9,
        wraps=False,
        rules=(FeatureRule(STATE_KEY, "STATE", 9), FeatureRule(ENV_STATE_KEY, "ENV")),
    ),
)
CONVENTIONS.register(
    "lerobot_libero",
    Convention(
        name="lerobot_libero",
        image_keys=dict(LEROBOT_IMAGE_KEYS),
        image_size=LEROBOT_IMAGE_SIZE,
        state_dim=8,
        settle_steps=NUM_SETTLE_STEPS,
        step_limits=dict(LEROBOT_TASK_SUITE_MAX_STEPS),
        default_step_limit=LEROBOT_DEFAULT_MAX_STEPS,
        language_key=LEROBOT_TASK_KEY,
        rules=(
            FeatureRule(STATE_KEY, "STATE", 8),
            *(FeatureRule(k, "VISUAL") for k in LEROBOT_IMAGE_KEYS.values()),
        ),
        mapper=_map_lerobot,
    ),
)
CONVENTIONS.register(
    "openvla_oft",
    Convention(
        name="openvla_oft",
        image_keys=dict(OFT_IMAGE_KEYS),
        image_size=OFT_ENV_IMAGE_SIZE,
        state_dim=8,
        settle_steps=NUM_SETTLE_STEPS,
        step_limits=dict(OFT_TASK_MAX_STEPS),
        language_key="instruction",
        wraps=False,
        rules=(
            FeatureRule("state", "STATE", 8),
            *(FeatureRule(k, "VISUAL") for k in OFT_IMAGE_KEYS.values()),
        ),
        mapper=_map_oft,
    ),
)


def get(convention: str | Convention) -> Convention:
    """The ``Convention`` of a name (or the convention itself).

    Raises:
        InputError: unknown name (lists the known ones).
    """
    if isinstance(convention, Convention):
        return convention
    try:
        return CONVENTIONS.get(convention)
    except ValueError as exc:
        raise InputError(f"policy.obs_convention: {exc}") from None


# ---------------------------------------------------------------------------------------------
# checkpoints


def checkpoint_input_features(path: str | Path) -> dict[str, dict[str, Any]]:
    """A saved policy's ``input_features`` from its ``config.json``; imports no torch/LeRobot.

    A LeRobot directory (``save_pretrained``: ``config.json`` with ``input_features``; LeRobot's
    training output ``.../pretrained_model`` or its parent) or our residual directory
    (``residual.json``: its base's features plus the residual's own ``obs_keys``, shape unknown).

    Args:
        path: the checkpoint directory.

    Returns:
        key -> ``{"type": str | None, "shape": tuple[int, ...] | None}``, in the file's order.

    Raises:
        InputError: no such directory, no ``config.json``, unreadable JSON, or no
            ``input_features`` mapping in it (names the file).
    """
    path = Path(path)
    marker = path / "residual.json"
    if marker.is_file():
        data = _read_json(marker)
        features = checkpoint_input_features(path / str(data.get("base", "base")))
        for key in data.get("obs_keys", []):
            features.setdefault(str(key), {"type": None, "shape": None})
        return features
    config = path / "config.json"
    if not config.is_file() and (path / "pretrained_model" / "config.json").is_file():
        config = path / "pretrained_model" / "config.json"
    if not config.is_file():
        raise InputError(f"{config}: no such file (policy.checkpoint must be a saved policy dir)")
    data = _read_json(config)
    features = data.get("input_features")
    if not isinstance(features, dict):
        raise InputError(f"{config}: no 'input_features' mapping (not a LeRobot policy config)")
    out = {}
    for key, feature in features.items():
        feature = feature if isinstance(feature, dict) else {}
        shape = feature.get("shape")
        out[str(key)] = {
            "type": feature.get("type"),
            "shape": tuple(int(s) for s in shape) if shape is not None else None,
        }
    return out


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: unreadable JSON ({type(exc).__name__})") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: not a JSON object")
    return data


def _feature_text(key: str, feature: Mapping[str, Any]) -> str:
    shape = feature.get("shape")
    return f"'{key}'" + (f" (shape {list(shape)})" if shape is not None else "")


def detect(
    input_features: Mapping[str, Mapping[str, Any]], source: str | Path | None = None
) -> str | None:
    """The convention a checkpoint's input features were trained in, when unambiguous.

    Args:
        input_features: key -> ``{"type", "shape"}`` (``checkpoint_input_features``; LeRobot's
            ``PolicyFeature``-like dicts).
        source: the checkpoint, for the error message.

    Returns:
        the one convention that provides every feature; None when several do (features that
        do not tell them apart, e.g. none at all, or a state of unknown size).

    Raises:
        InputError: no convention provides them all; one line naming the first feature the
            closest convention (fewest features it cannot give) lacks.
    """
    problems: dict[str, list[tuple[str, str]]] = {}
    for name, conv in CONVENTIONS.items():
        problems[name] = [
            (key, why)
            for key, feature in input_features.items()
            if (why := conv.feature_problem(key, dict(feature))) is not None
        ]
    matches = [name for name, bad in problems.items() if not bad]
    if len(matches) == 1:
        return matches[0]
    if matches:
        return None
    closest = min(problems, key=lambda n: (len(problems[n]), n != "crest"))
    key, why = problems[closest][0]
    where = f"{source}: " if source is not None else ""
    raise InputError(
        f"{where}input feature {_feature_text(key, input_features[key])} matches no observation "
        f"convention (closest: {closest}; the feature {why}); known: "
        f"{', '.join(CONVENTIONS.known())}"
    )


def cameras_and_size(
    convention: str | Convention, input_features: Mapping[str, Mapping[str, Any]] | None
) -> tuple[tuple[str, ...], int | None]:
    """The cameras to render (our names) and their side for a policy under ``convention``.

    Args:
        convention: a convention (or its name).
        input_features: the checkpoint's input features, or None (no checkpoint).

    Returns:
        ``(cameras, image_size)``. With features: the cameras its image features read, in
        their order (``crest``: ``observation.images.<camera>``; the LIBERO conventions: their
        keys mapped back to ``agentview`` / ``wrist``) and the side of their (3, H, W) shape;
        ``()`` and the convention's size when it reads no image. Without features: the
        convention's default cameras and size (``crest``: none, None).

    Raises:
        InputError: image features of different sizes, or a non-square one (names it).
    """
    conv = get(convention)
    if input_features is None:
        return conv.cameras, conv.image_size
    back = {key: camera for camera, key in conv.image_keys.items()}
    cameras, sizes = [], {}
    for key, feature in input_features.items():
        if conv.name == "crest" and key.startswith(IMAGE_PREFIX):
            camera = key[len(IMAGE_PREFIX) :]
        elif key in back:
            camera = back[key]
        else:
            continue
        cameras.append(camera)
        shape = feature.get("shape")
        if shape is not None:
            h, w = (shape[1], shape[2]) if shape[0] == 3 else (shape[0], shape[1])
            if h != w:
                raise InputError(
                    f"input feature '{key}' is {h}x{w}: task.image_size renders square images"
                )
            sizes[key] = int(h)
    if len(set(sizes.values())) > 1:
        raise InputError(f"image input features of different sizes: {sizes}")
    size = next(iter(sizes.values())) if sizes else conv.image_size
    return tuple(cameras), size


# ---------------------------------------------------------------------------------------------
# the wrapper


class ConventionPolicy:
    """A policy acting on our observations through its own observation convention.

    ``act`` maps each batch with ``Convention.map`` (adding the instruction where the
    convention carries one) and calls the inner policy; actions pass through unchanged (both
    LIBERO conventions act in our action space: OSC_POSE delta + gripper, [-1, 1]).
    ``policy_id`` is the inner policy's, unchanged: the convention of a checkpoint is read off
    the checkpoint itself (``detect``), so it adds nothing to the weights' identity, and the run
    records it with the task's view. ``needs_images`` (which envs' images the next ``act``
    reads: the rollout renders only those) is the inner policy's, or all True. Other attributes
    (``reset_envs``, ``save``, ``model``, ``n_action_steps``, ...) are the inner policy's.

    Args:
        inner: the policy (``Policy`` protocol) trained in ``convention``.
        convention: a convention name or ``Convention``.
        instruction: the task's language (``lerobot_libero``'s ``task``; ignored otherwise).
    """

    def __init__(self, inner, convention: str | Convention, instruction: str = ""):
        self.inner = inner
        self.convention = get(convention)
        self.instruction = instruction
        self._n_envs = 1

    @property
    def policy_id(self) -> str:
        """The inner policy's id."""
        return self.inner.policy_id

    def reset(self, n_envs: int = 1) -> None:
        """Start ``n_envs`` fresh episodes of the inner policy."""
        self._n_envs = int(n_envs)
        self.inner.reset(n_envs)

    def act(self, obs: ObservationBatch) -> np.ndarray:
        """Actions (B, 7) float32 of the inner policy for our observations (B, ...)."""
        self._n_envs = len(next(iter(obs.values())))
        return self.inner.act(self.convention.map(obs, self.instruction))

    def needs_images(self) -> np.ndarray:
        """Whether the next ``act`` reads env ``i``'s images, bool (B,): the inner policy's.

        An inner policy without ``needs_images`` reads every step: all True (B from the last
        ``act``, else the last ``reset``).
        """
        ask = getattr(self.inner, "needs_images", None)
        if ask is not None:
            return np.asarray(ask(), dtype=bool)
        return np.ones(self._n_envs, dtype=bool)

    def __getattr__(self, name: str):
        if name == "inner":  # not yet set (unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.inner, name)

    def __repr__(self) -> str:
        return f"ConventionPolicy({self.inner!r}, {self.convention.name!r})"


def wrap(policy, convention: str | Convention, instruction: str = ""):
    """``policy`` in ``ConventionPolicy`` when the convention maps observations, else as is."""
    conv = get(convention)
    return ConventionPolicy(policy, conv, instruction) if conv.wraps else policy

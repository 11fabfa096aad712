"""The two kinds of policy ``umibridge deploy`` runs: a recorded episode's actions and a LeRobot policy folder."""

from __future__ import annotations

import contextlib
import hashlib
import json
import time
from collections import deque
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from lerobot.policies.utils import prepare_observation_for_inference
from lerobot.utils.constants import POLICY_POSTPROCESSOR_DEFAULT_NAME, POLICY_PREPROCESSOR_DEFAULT_NAME

from umibridge.config import InputError, looks_like_local_path, one_line
from umibridge.converters.reader import open_dataset
from umibridge.geometry import ARM_ORDER, pose9d_to_pose
from umibridge.io import read_json
from umibridge.lerobot_compat import check_weights_loaded, pi05_sizes_for
from umibridge.robots.marvin.marvin import VECTOR_KEYS, dict_to_vector, vector_to_dict
from umibridge.schema import (
    ACTION_KEY,
    CAMERA_ROLES,
    EE_POSE_KEY,
    STATE_KEY,
    PolicyMetaError,
    policy_state_convention,
)


class DeployError(InputError, RuntimeError):
    """The deploy run could not start (bad policy spec, missing episode, unreachable start pose)."""


class ReplayPolicy:
    """Replays one recorded episode's 20-D relative actions, one per ``select_action`` call.

    Args:
        actions: (N, 20) ``action`` rows of the episode.
        ee_pose: (N, 18) ``observation.ee_pose`` rows (absolute TCP poses, body frame) of the same
            episode: the start pose and the reference trajectory.
        task: the episode's instruction (what a learned policy is asked to do from its start).
    """

    def __init__(self, actions: np.ndarray, ee_pose: np.ndarray, task: str = "",
                 start_width: dict[str, float] | None = None) -> None:
        self.actions = np.asarray(actions, dtype=np.float64)
        self.ee_pose = np.asarray(ee_pose, dtype=np.float64)
        self.task = task
        self._start_width = start_width
        # Converted once: the start pose and every tick's tracking error read these.
        self._reference = [{a: pose9d_to_pose(row[9 * i:9 * i + 9]) for i, a in enumerate(ARM_ORDER)}
                           for row in self.ee_pose]
        self._t = 0

    @classmethod
    def from_dataset(cls, root: str | Path, episode: int = 0) -> ReplayPolicy:
        """Load ``episode`` of the LeRobot dataset at ``root`` (tabular columns only, no video decode)."""
        root = Path(root)
        info_path = root / "meta" / "info.json"
        if not info_path.is_file():
            state = "has no meta/info.json" if root.is_dir() else "does not exist"
            raise DeployError(f"replay dataset {root} {state}: expected a converted Marvin LeRobot dataset "
                              f"(a folder with meta/info.json)")
        n_episodes = int(read_json(info_path).get("total_episodes", 0))
        if not 0 <= episode < n_episodes:
            raise DeployError(f"episode {episode} not found in {root}: it has episodes 0..{n_episodes - 1}")
        ds = open_dataset(root, episodes=[episode])
        missing = [k for k in (ACTION_KEY, EE_POSE_KEY, STATE_KEY) if k not in ds.features]
        if missing:
            raise DeployError(f"{root} lacks {', '.join(map(repr, missing))}; is it a Marvin dataset?")
        hf = ds.hf_dataset.with_format("numpy")
        ep = np.asarray(hf["episode_index"])
        rows = np.nonzero(ep == episode)[0]
        if len(rows) == 0:
            raise DeployError(f"episode {episode} not found in {root}")
        tasks = ds.meta.episodes[episode]["tasks"]
        state0 = np.asarray(hf[STATE_KEY][int(rows[0])], dtype=np.float64)
        start_width = {a: float(state0[10 * i + 9]) for i, a in enumerate(ARM_ORDER)}  # the absolute g of frame 0
        return cls(np.stack(hf[ACTION_KEY])[rows], np.stack(hf[EE_POSE_KEY])[rows], str(tasks[0]) if tasks else "",
                   start_width)

    def __len__(self) -> int:
        return len(self.actions)

    def reset(self) -> None:
        """Start again from the first action."""
        self._t = 0

    def select_action(self, observation: dict) -> dict[str, float]:
        """The next recorded action (the last one repeats once the episode is over)."""
        a = self.actions[min(self._t, len(self.actions) - 1)]
        self._t += 1
        return vector_to_dict(a)

    def start_poses(self) -> dict[str, np.ndarray]:
        """Absolute TCP poses of the episode's first frame."""
        return self._reference[0]

    def start_width(self) -> dict[str, float] | None:
        """Arm -> gripper opening (metres) of the episode's first frame (None: not known, e.g. built from arrays)."""
        return None if self._start_width is None else dict(self._start_width)

    def reference_poses(self) -> list[dict[str, np.ndarray]]:
        """Per frame, arm -> 4x4 recorded TCP pose."""
        return self._reference


CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
PROCESSOR_FILES = (f"{POLICY_PREPROCESSOR_DEFAULT_NAME}.json", f"{POLICY_POSTPROCESSOR_DEFAULT_NAME}.json")
"""What LeRobot loads from a policy folder: ``PreTrainedConfig`` reads the config, ``from_pretrained`` the
weights, ``make_pre_post_processors(pretrained_path=...)`` the two processor pipelines and each step's
``state_file`` (the normalizer's statistics)."""
LOCAL_REFERENCES = {CONFIG_FILE: ("vlm_model_name", "text_tokenizer_name"), "processor": ("tokenizer_name",)}
"""Fields LeRobot loads another model folder from (SmolVLA's VLM config and processor, pi0.5's tokenizer, whose
folder also gives a tiny pi0.5 its sizes: :mod:`umibridge.policy.tiny_pi05`; the tokenizer step):
a local one that does not exist is named here, or LeRobot would look it up on the Hub and fail with
``OSError``/``HFValidationError``/``LocalEntryNotFoundError``. Hub ids (``org/name``) are left to LeRobot."""


def _read_json_object(path: Path, what: str) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise DeployError(f"{path}: the policy folder's {what} is not readable JSON "
                          f"({type(e).__name__}: {e})") from None
    if not isinstance(data, dict):
        raise DeployError(f"{path}: the policy folder's {what} must be a JSON object, got {type(data).__name__}")
    return data


def _check_local_reference(folder: Path, source: Path, field: str, value: Any) -> None:
    if isinstance(value, str) and value and looks_like_local_path(value) and not Path(value).expanduser().exists():
        raise DeployError(f"{source}: {field} names {value}, which does not exist (the policy folder {folder} "
                          f"needs it; a local path is never looked up on the Hub)")


def check_policy_folder(path: str | Path) -> Path:
    """Check that ``path`` holds everything LeRobot will load, before it loads anything.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        DeployError: one line naming the first missing or unreadable file: the folder itself,
            ``config.json``, ``model.safetensors``, a processor JSON, a processor step's ``state_file``
            (the normalizer's statistics), a step's saved artifact (the tokenizer folder LeRobot 0.7 saves),
            or a local VLM / tokenizer folder the config names. Without this,
            LeRobot raises ``FileNotFoundError`` from deep in its loaders, or turns the local path into a Hub
            repo id and fails with ``LocalEntryNotFoundError ... check your connection``.
    """
    folder = Path(path)
    if not folder.is_dir():
        state = "is not a folder" if folder.exists() else "does not exist"
        raise DeployError(f"policy folder {folder} {state}: expected a LeRobot policy folder "
                          f"({CONFIG_FILE}, {WEIGHTS_FILE}, {', '.join(PROCESSOR_FILES)})")
    missing = [name for name in (CONFIG_FILE, WEIGHTS_FILE, *PROCESSOR_FILES) if not (folder / name).is_file()]
    if missing:
        raise DeployError(f"policy folder {folder} has no {', '.join(missing)}: a LeRobot policy folder needs "
                          f"{CONFIG_FILE}, {WEIGHTS_FILE} and {', '.join(PROCESSOR_FILES)} (as save_pretrained "
                          "writes them)")
    config = _read_json_object(folder / CONFIG_FILE, CONFIG_FILE)
    for field in LOCAL_REFERENCES[CONFIG_FILE]:
        _check_local_reference(folder, folder / CONFIG_FILE, field, config.get(field))
    for name in PROCESSOR_FILES:
        steps = _read_json_object(folder / name, name).get("steps")
        if not isinstance(steps, list):
            raise DeployError(f"{folder / name}: expected a processor pipeline with a 'steps' list")
        for i, step in enumerate(steps):
            if not isinstance(step, dict):
                continue  # LeRobot's own validation names it
            state = step.get("state_file")
            if isinstance(state, str) and not (folder / state).is_file():
                raise DeployError(f"policy folder {folder} has no {state}: {name} step {i} "
                                  f"({step.get('registry_name') or step.get('class')}) loads its state from it "
                                  "(e.g. the normalizer's statistics)")
            artifacts = step.get("artifacts") if isinstance(step.get("artifacts"), dict) else {}
            for field, artifact in artifacts.items():  # LeRobot 0.7 saves e.g. the tokenizer into the folder
                if isinstance(artifact, str) and not (folder / artifact).exists():
                    raise DeployError(f"policy folder {folder} has no {artifact}: {name} step {i} "
                                      f"({step.get('registry_name') or step.get('class')}) loads its {field} "
                                      "from it")
            step_config = step.get("config") if isinstance(step.get("config"), dict) else {}
            for field in LOCAL_REFERENCES["processor"]:
                _check_local_reference(folder, folder / name, f"step {i} {field}", step_config.get(field))
    return folder


@contextlib.contextmanager
def _named_load_error(folder: Path, what: str) -> Iterator[None]:
    """Turn LeRobot's failure to read a present but damaged file into one :class:`DeployError` naming it.

    :func:`check_policy_folder` has already seen every file exist; what fails here is its content: a
    torn JSON, an unknown policy ``type`` (draccus' ``DecodingError``), truncated weights
    (``SafetensorError``) or weights of another shape (``RuntimeError`` from ``load_state_dict``).
    ``umibridge --debug`` shows the original traceback.
    """
    from draccus.utils import DecodingError, ParsingError
    from safetensors import SafetensorError

    try:
        yield
    except (OSError, ValueError, KeyError, RuntimeError, SafetensorError, DecodingError, ParsingError) as e:
        raise DeployError(f"{folder}: {what} does not load ({type(e).__name__}: {one_line(e)[:300]}); "
                          "export the policy again (umibridge train-policy writes <out>/policy)") from e


class LeRobotPolicy:
    """A LeRobot policy folder behind the robot's dict interface: observation dict -> 20-D action dict.

    Loads with LeRobot's own factory (``PreTrainedConfig`` -> the registered policy class ->
    ``from_pretrained``) and the folder's saved pre/post-processors (normalisation, tokenizer), so
    whatever LeRobot can load and ``select_action`` on runs here unchanged.

    Args:
        path: the policy folder.
        task: the instruction given to the policy at every step.
        device: torch device name.

    Attributes:
        state: the ``observation.state`` convention the policy was trained on (its folder's ``umibridge.json``;
            ``relative`` without one): the robot must report that state (``MarvinRobotConfig.state``).

    Raises:
        DeployError: not a policy folder or a file of it is missing (:func:`check_policy_folder`), or its
            inputs/outputs do not fit the Marvin.
    """

    def __init__(self, path: str | Path, task: str, device: str = "cpu") -> None:
        self.path = check_policy_folder(path)
        self.task = task
        self.device = torch.device(device)
        with _named_load_error(self.path, CONFIG_FILE):
            cfg = PreTrainedConfig.from_pretrained(self.path)
        cfg.device = self.device.type
        self.type = cfg.type
        # a tiny pi0.5 is the stock class built at the sizes of the folder its config names (tiny_pi05)
        with _named_load_error(self.path, WEIGHTS_FILE), pi05_sizes_for(cfg):
            self.policy = get_policy_class(cfg.type).from_pretrained(self.path, config=cfg).to(self.device).eval()
            if cfg.type == "pi05":  # its loader returns random weights on any load error (check_weights_loaded)
                check_weights_loaded(self.policy, self.path / WEIGHTS_FILE)
        with _named_load_error(self.path, " / ".join(PROCESSOR_FILES)):
            self.pre, self.post = make_pre_post_processors(cfg, pretrained_path=str(self.path))
        self.image_keys = list(cfg.image_features)
        roles = {f"observation.images.{r}" for r in CAMERA_ROLES}
        unknown = [k for k in self.image_keys if k not in roles]
        action = cfg.output_features.get(ACTION_KEY)
        if unknown or action is None or tuple(action.shape) != (len(VECTOR_KEYS),):
            raise DeployError(f"{self.path}: the policy reads cameras {unknown or self.image_keys} and outputs "
                              f"{None if action is None else tuple(action.shape)}; the Marvin gives "
                              f"{sorted(roles)} and takes a ({len(VECTOR_KEYS)},) relative action")
        try:
            self.state = policy_state_convention(self.path)
        except PolicyMetaError as e:
            raise DeployError(str(e)) from None
        self.n_action_steps = max(1, int(getattr(cfg, "n_action_steps", 1) or 1))
        self._queue: deque[np.ndarray] = deque()
        self.inference_s: list[float] = []

    def identity(self) -> dict[str, str]:
        """Which policy ran: folder, LeRobot type and the weights' content hash."""
        digest = hashlib.sha256((self.path / WEIGHTS_FILE).read_bytes()).hexdigest()
        return {"path": str(self.path), "type": self.type, "model_sha256": digest[:16]}

    @property
    def views(self) -> tuple[str, ...]:
        """The camera roles the policy reads (``head``, ``left_wrist``, ``right_wrist``)."""
        return tuple(k.removeprefix("observation.images.") for k in self.image_keys)

    def reset(self, task: str | None = None) -> None:
        """A new episode: clear the action queue (and the policy's own); optionally a new instruction."""
        self.policy.reset()
        self._queue.clear()
        if task is not None:
            self.task = task

    def needs_observation(self) -> bool:
        """Whether the next :meth:`select_action` reads its observation (the chunk queue is empty)."""
        return not self._queue

    def predict_chunk(self, observation: dict) -> np.ndarray:
        """The policy's whole action chunk for one observation: ``(H, 20)``, unnormalised.

        LeRobot's ``predict_action`` path (``prepare_observation_for_inference`` -> preprocessor -> policy ->
        postprocessor) with ``predict_action_chunk`` in place of ``select_action``: the same forward pass that
        fills SmolVLA's and π0.5's action queues.
        """
        frame: dict[str, Any] = {STATE_KEY: dict_to_vector(observation).astype(np.float32)}
        for key in self.image_keys:
            frame[key] = np.ascontiguousarray(observation[key.removeprefix("observation.images.")])
        t0 = time.perf_counter()
        with torch.inference_mode():
            batch = self.pre(prepare_observation_for_inference(frame, self.device, self.task, "marvin"))
            chunk = self.post(self.policy.predict_action_chunk(batch))
        self.inference_s.append(time.perf_counter() - t0)
        return chunk.reshape(-1, len(VECTOR_KEYS)).float().cpu().numpy()

    def select_action(self, observation: dict) -> dict[str, float]:
        """The next 20-D relative action: the first ``n_action_steps`` of each predicted chunk, one per tick.

        As LeRobot's own ``select_action`` queues them; the observation is read only when the queue is empty, so
        a loop that asks :meth:`needs_observation` first renders or reads the cameras once per chunk.
        """
        if not self._queue:
            self._queue.extend(self.predict_chunk(observation)[: self.n_action_steps])
        return vector_to_dict(self._queue.popleft())

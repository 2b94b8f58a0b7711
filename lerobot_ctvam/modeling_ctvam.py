"""CTVAMPolicy: LeRobot glue (batches, action queue, checkpoints) over the `CTVAM` network."""

import contextlib
import json
import logging
import time
from collections import deque
from contextvars import ContextVar
from pathlib import Path
from typing import Any

import torch
from lerobot.policies.checkpoint import SafetensorsCheckpoint
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from lerobot.policies.rtc.modeling_rtc import RTCProcessor
from lerobot.utils.constants import ACTION, OBS_STATE
from safetensors import SafetensorError, safe_open
from torch import Tensor

from lerobot_ctvam.nn.augment import random_shift
from lerobot_ctvam.configuration_ctvam import CTVAMConfig
from lerobot_ctvam.fingerprint import OBS_FINGERPRINT, check_fingerprint, digest_of, fingerprint_of
from lerobot_ctvam.sampling.flow import uniform_noise
from lerobot_ctvam.sampling.inpainting import Inpainting, Join, join_for
from lerobot_ctvam.nn.model import CTVAM, Observation, plan_target
from lerobot_ctvam.runtime import backend_choice, int8_success
from lerobot_ctvam.runtime.openvino_backend import PRECISIONS, OpenVINOCTVAM, cpu_capabilities, graph_cache_root
from lerobot_ctvam.processor_ctvam import OBS_TASK_ID, check_saved_processors

# Set while a CT-VAM checkpoint is loaded: its weights already hold the backbone, so the DINOv3
# weights named by `vision_backbone` are not fetched again (and need not be reachable offline).
_LOADING_CHECKPOINT: ContextVar[bool] = ContextVar("ctvam_loading_checkpoint", default=False)
logger = logging.getLogger(__name__)
# A normalised state beyond this (training data: about 1-5) is warned about once per episode: wrong units,
# order or statistics give other actions without any error.
FAR_STATE_ABS = 10.0
# Set by from_pretrained(..., allow_missing_fingerprint=True): weights without a fingerprint digest load.
_ALLOW_MISSING_FINGERPRINT: ContextVar[bool] = ContextVar("ctvam_allow_missing_fingerprint", default=False)


def check_local_checkpoint(pretrained_name_or_path) -> None:
    """Clear errors for a checkpoint folder that is not there or whose config.json is not a CT-VAM's, before
    LeRobot reports them as an invalid repo id, a bare JSON decoding error or 40 unknown fields. Names that
    can only be paths (absolute, ./ ~/, more than one '/') must exist; 'namespace/name' may be a Hub repo."""
    text = str(pretrained_name_or_path)
    path = Path(text).expanduser()
    if not path.exists():
        if text.startswith(("/", ".", "~")) or text.count("/") > 1 or "\\" in text:
            raise FileNotFoundError(
                f"No CT-VAM checkpoint at {text}: there is no such directory (a Hub repo id has the form "
                "'namespace/name')."
            )
        return
    config_file = path / "config.json"
    if not path.is_dir() or not config_file.is_file():
        return  # LeRobot's own error names the missing file
    try:
        policy_type = json.loads(config_file.read_text()).get("type")
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError) as error:
        raise ValueError(f"{config_file} is not a valid JSON policy config: {error}") from error
    if policy_type != CTVAMPolicy.name:
        raise ValueError(
            f"{config_file} is the config of policy type {policy_type!r}, not of a CT-VAM ('ctvam'): load it with "
            "that policy's class (or lerobot.policies.factory.make_policy), or point at a CT-VAM checkpoint."
        )



class CTVAMPolicy(PreTrainedPolicy):
    config_class = CTVAMConfig
    name = "ctvam"

    def __init__(self, config: CTVAMConfig, dataset_meta: Any | None = None, **kwargs):
        super().__init__(config)
        config.validate_features()
        config.take_tasks_from(dataset_meta)
        if not config.tasks:
            raise ValueError(
                "CT-VAM needs its task vocabulary: train from a LeRobot dataset (its task strings are used) "
                "or set --policy.tasks='[\"task a\", \"task b\"]'."
            )
        self.primary_key, wrist_key = config.camera_keys
        self.wrist_key = None if wrist_key == self.primary_key else wrist_key
        self.state_dim = config.robot_state_feature.shape[0]
        self.action_dim = config.action_feature.shape[0]
        aux_dim = config.aux_target_feature.shape[0] if config.aux_target_key else config.plan_target_dim
        self.model = CTVAM(
            config,
            self.state_dim,
            self.action_dim,
            load_pretrained_backbone=not _LOADING_CHECKPOINT.get(),
            aux_target_dim=aux_dim,
        )
        self.fingerprint = fingerprint_of(config)
        # Travels with the weights, so a config.json edited after training (e.g. tasks reordered) is caught.
        digest = torch.tensor(list(digest_of(self.fingerprint)), dtype=torch.uint8)
        self.register_buffer("fingerprint_digest", digest)
        self.init_rtc_processor()
        # inference_backend="openvino*": one per precision, built at load or first chunk
        self._openvino: dict[str, OpenVINOCTVAM] = {}
        self._chosen_backend: str | None = None  # inference_backend="auto": measured when a checkpoint loads
        self._checkpoint_source: tuple[str, str | None] | None = None  # (path or repo, revision) it was loaded from
        self.reset()

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, allow_missing_fingerprint: bool = False, **kwargs):
        """LeRobot's loader, with clear errors for a missing folder, a config.json of another policy and
        files that cannot be read. allow_missing_fingerprint: load weights that carry no fingerprint digest
        (saved before digests existed; the task order of config.json is then taken on trust)."""
        if kwargs.get("config") is None:
            check_local_checkpoint(pretrained_name_or_path)
        token = _LOADING_CHECKPOINT.set(True)
        allow = _ALLOW_MISSING_FINGERPRINT.set(allow_missing_fingerprint)
        try:
            policy = super().from_pretrained(pretrained_name_or_path, **kwargs)
        finally:
            _ALLOW_MISSING_FINGERPRINT.reset(allow)
            _LOADING_CHECKPOINT.reset(token)
        policy._checkpoint_source = (str(pretrained_name_or_path), kwargs.get("revision"))
        if policy.config.inference_backend != "torch":  # convert now, not in a robot's control loop
            policy.prepare_backend()
        return policy

    @classmethod
    def _load_checkpoint(cls, model, checkpoint: SafetensorsCheckpoint, map_location: str, strict: bool):
        """Refuse weights that do not match this architecture or its config.json, with the names of what
        differs; then load them through LeRobot's loader (its device resolution, its ``strict``, shards)."""
        path = checkpoint.files[0] if len(checkpoint.files) == 1 else checkpoint.files[0].parent
        try:
            shapes = checkpoint.shapes()
            trained_for = None
            for file in checkpoint.files:  # read the digest alone, not every tensor
                with safe_open(file, framework="pt") as weights:
                    if "fingerprint_digest" in weights.keys():  # noqa: SIM118
                        trained_for = weights.get_tensor("fingerprint_digest")
        except (OSError, SafetensorError) as error:
            raise ValueError(f"Cannot read the CT-VAM weights {path}: {error}") from error
        expected = {key: tuple(value.shape) for key, value in model.state_dict().items()}
        if trained_for is None and not _ALLOW_MISSING_FINGERPRINT.get():
            raise ValueError(
                f"The CT-VAM weights {path} carry no fingerprint_digest, so nothing shows that config.json's task "
                f"order ({model.config.tasks}) and feature shapes are the ones they were trained with. If the "
                "checkpoint predates digests, load it with CTVAMPolicy.from_pretrained(path, "
                "allow_missing_fingerprint=True) and save_pretrained it again to add one."
            )
        if trained_for is not None and not torch.equal(trained_for, model.fingerprint_digest.cpu()):
            raise ValueError(
                f"The CT-VAM weights {path} were trained for another task vocabulary or feature shapes than "
                f"its config.json describes (tasks in id order: {model.config.tasks}; features: "
                f"{model.fingerprint['features']}). Was config.json edited, or copied from another checkpoint?"
            )
        check_saved_processors(checkpoint.files[0].parent)
        model.check_saved_preprocessor(checkpoint.files[0].parent / "policy_preprocessor.json")
        missing = sorted(set(expected) - set(shapes) - {"fingerprint_digest"})  # allowed missing above
        unexpected = sorted(set(shapes) - set(expected))
        mismatched = [
            f"{k}: checkpoint {shapes[k]} vs model {expected[k]}" for k in set(shapes) & set(expected) if shapes[k] != expected[k]
        ]
        if missing or unexpected or mismatched:
            raise ValueError(
                f"Incompatible CT-VAM checkpoint {path}: missing {missing[:5]}, unexpected "
                f"{unexpected[:5]}, shape mismatches {sorted(mismatched)[:5]} (showing at most 5 each)."
            )
        return super()._load_checkpoint(model, checkpoint, map_location, strict)

    def check_saved_preprocessor(self, path: Path) -> None:
        """Refuse a checkpoint folder whose preprocessor was built for another policy."""
        if not path.is_file():
            return
        steps = json.loads(path.read_text()).get("steps", [])
        for step in steps:
            if step.get("registry_name") == "ctvam_task_id":
                config = step.get("config", {})
                stored = config.get("fingerprint")
                # The task list the step maps with, and the fingerprint it hands the policy: both must match.
                used = {"tasks": config.get("tasks", []), "features": (stored or self.fingerprint)["features"]}
                check_fingerprint(self.fingerprint, used, f"The preprocessor {path}")
                if stored is not None:
                    check_fingerprint(self.fingerprint, stored, f"The preprocessor {path}")

    def get_optim_params(self) -> list[dict]:
        backbone = [p for p in self.model.backbone.parameters() if p.requires_grad]
        backbone_ids = {id(p) for p in backbone}
        rest = [p for p in self.model.parameters() if p.requires_grad and id(p) not in backbone_ids]
        groups = [{"params": rest}]
        if backbone:
            groups.append({"params": backbone, "lr": self.config.optimizer_lr_backbone})
        return groups

    def reset(self):
        """Clear the action queue and the observation history (call at every episode start)."""
        self._action_queue: deque[Tensor] = deque(maxlen=self.config.n_action_steps)
        self._obs_history: dict[str, deque[Tensor]] = {
            key: deque(maxlen=self.config.n_obs_steps) for key in self._history_keys
        }
        self._episode_batch_size: int | None = None  # the batch size the queue and the history hold
        self._warned_far_state = False

    @property
    def _history_keys(self) -> list[str]:
        return [k for k in (self.primary_key, self.wrist_key, OBS_STATE) if k is not None]

    # ----- batch checks -------------------------------------------------------------------------

    def _check_inputs(self, batch: dict[str, Tensor], with_time: bool) -> None:
        """Clear errors for a (preprocessed) batch. with_time: tensors carry a T = n_obs_steps axis."""
        missing = [k for k in (*self._history_keys, OBS_TASK_ID) if k not in batch]
        if missing:
            hint = " Run the batch through the CT-VAM preprocessor first." if OBS_TASK_ID in missing else ""
            raise KeyError(f"CT-VAM batch is missing {missing}; it has {sorted(batch)}.{hint}")
        keys = (*self._history_keys, OBS_TASK_ID)
        not_tensors = {k: type(batch[k]).__name__ for k in keys if not isinstance(batch[k], Tensor)}
        if not_tensors:
            raise TypeError(f"CT-VAM batch values must be torch tensors; {not_tensors} are not.")
        sizes = {k: batch[k].shape[0] for k in keys if batch[k].dim() > 0}
        if len(set(sizes.values())) > 1:
            raise ValueError(f"CT-VAM batch keys have different batch sizes (first dimension): {sizes}.")
        if 0 in sizes.values():
            raise ValueError(f"CT-VAM got an empty batch (batch size 0): {sizes}.")
        size = self.config.image_size
        time = (self.config.n_obs_steps,) if with_time else ()
        for key in (self.primary_key, self.wrist_key):
            if key is None:
                continue
            img, expected = batch[key], (*time, 3, size, size)
            if img.dim() != len(expected) + 1 or tuple(img.shape[1:]) != expected:
                raise ValueError(
                    f"Camera '{key}' has shape {tuple(img.shape)}; CT-VAM expects "
                    f"(B, {', '.join(map(str, expected))}) after its preprocessor (which resizes to image_size)."
                )
            if not torch.isfinite(img).all():
                raise ValueError(f"Camera '{key}' contains NaN or inf.")
        state = batch[OBS_STATE]
        if state.dim() != 2 + len(time) or tuple(state.shape[1:]) != (*time, self.state_dim):
            raise ValueError(
                f"'{OBS_STATE}' has shape {tuple(state.shape)}; expected (B, {', '.join(map(str, (*time, self.state_dim)))})."
            )
        if not torch.isfinite(state).all():
            raise ValueError(f"'{OBS_STATE}' contains NaN or inf.")
        if OBS_FINGERPRINT in batch:
            check_fingerprint(self.fingerprint, batch[OBS_FINGERPRINT], "The preprocessor that made this batch")
        task_id = batch[OBS_TASK_ID]
        if ((task_id < 0) | (task_id >= len(self.config.tasks))).any():
            raise ValueError(f"Task ids {task_id.tolist()} out of range for the {len(self.config.tasks)} known tasks.")

    def _observation(self, batch: dict[str, Tensor]) -> Observation:
        """Model inputs from a checked batch whose camera and state tensors carry the T axis."""
        return Observation(
            primary=batch[self.primary_key],
            wrist=batch[self.wrist_key] if self.wrist_key else None,
            state=batch[OBS_STATE],
            task_id=batch[OBS_TASK_ID].long().view(-1),
        )

    # ----- training -----------------------------------------------------------------------------

    def _with_time_axis(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """A checked, preprocessed dataset batch whose history keys carry the T axis."""
        with_time = self.config.n_obs_steps > 1
        self._check_inputs(batch, with_time)
        if not with_time:  # LeRobot drops the T axis when n_obs_steps == 1
            batch = {**batch, **{k: batch[k][:, None] for k in self._history_keys}}
        return batch

    def _aux_target(self, batch: dict[str, Tensor]) -> Tensor:
        """The newest frame's aux_target_key vector (B, d_t) of a dataset batch."""
        if self.config.aux_target_key not in batch:
            raise KeyError(
                f"aux_target_key '{self.config.aux_target_key}' is not in the training batch; record it "
                "(ctvam-record --positions=true) or unset --policy.aux_target_key."
            )
        target = batch[self.config.aux_target_key]
        return target[:, -1] if target.dim() == 3 else target

    def perceive(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """The perception head's estimate of aux_target_key and the target itself, both (B, d_t) and
        normalised, for a preprocessed dataset batch (ctvam-bench perception)."""
        if not self.config.aux_target_key:
            raise ValueError("This CT-VAM was trained without --policy.aux_target_key: it has no perception head.")
        batch = self._with_time_axis(batch)
        _, perceived = self.model._encode(self._observation(batch))
        return perceived, self._aux_target(batch)

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        batch = self._with_time_axis(batch)
        if self.training:
            cameras = [k for k in (self.primary_key, self.wrist_key) if k is not None]
            batch = {**batch, **{k: random_shift(batch[k], self.config.image_random_shift) for k in cameras}}
        obs = self._observation(batch)
        actions, is_pad = batch[ACTION], batch.get("action_is_pad")
        horizon = len(self.config.action_delta_indices)
        if actions.shape[1:] != (horizon, self.action_dim):
            raise ValueError(f"'{ACTION}' has shape {tuple(actions.shape)}; expected (B, {horizon}, {self.action_dim}).")
        aux_target = self._aux_target(batch) if self.config.aux_target_key else None
        aux_mask = None
        if self.config.plan_target_horizon:  # the chunk is learned by the flow, what follows by the perception head
            h, w = self.config.chunk_size, self.config.plan_window
            aux_target, aux_mask = plan_target(actions[:, w:], None if is_pad is None else is_pad[:, w:], w)
            actions, is_pad = actions[:, :h], None if is_pad is None else is_pad[:, :h]
        loss, aux = self.model.loss(obs, actions, is_pad, reduction=reduction, aux_target=aux_target, aux_mask=aux_mask)
        info = {"loss": loss.detach().mean().item(), **self.model.gate_values()}
        if aux is not None:
            info["aux_mse"] = aux.detach().mean().item()
        return loss, info

    # ----- inference ----------------------------------------------------------------------------

    def _remember(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """Check the current frame, push it into the history, return a batch whose history keys carry T."""
        self._check_inputs(batch, with_time=False)
        batch_size = batch[OBS_STATE].shape[0]
        if self._episode_batch_size not in (None, batch_size):
            # A queue of B actions and a history of B frames cannot serve another batch size.
            logger.warning(
                "CT-VAM got a batch of %d after batches of %d without reset(): starting a new episode (the "
                "action queue and observation history are dropped). Call policy.reset() at episode starts.",
                batch_size, self._episode_batch_size,
            )  # fmt: skip
            self.reset()
        self._episode_batch_size = batch_size
        self._warn_far_state(batch[OBS_STATE])
        stacked = dict(batch)
        for key in self._history_keys:
            history = self._obs_history[key]
            history.append(batch[key])
            while len(history) < history.maxlen:  # the first frame fills the history at episode start
                history.appendleft(batch[key])
            stacked[key] = torch.stack(list(history), dim=1)
        return stacked

    def _warn_far_state(self, state: Tensor) -> None:
        """Once per episode: a normalised state far outside the training range (wrong units, order, stats)."""
        if self._warned_far_state:
            return
        far = state.abs().amax(dim=0)
        if far.max() > FAR_STATE_ABS:
            self._warned_far_state = True
            logger.warning(
                "CT-VAM's normalised '%s' reaches |x| = %.3g (entries %s), far outside its training range "
                "(about 1-5 there): its actions are extrapolated. Check the state's units, order and the "
                "checkpoint's statistics. (Said once per episode.)",
                OBS_STATE, far.max().item(), (far > FAR_STATE_ABS).nonzero().view(-1).tolist(),
            )  # fmt: skip

    def _autocast(self):
        if self.config.inference_autocast_bf16:
            return torch.autocast(device_type=torch.device(self.config.device).type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def train(self, mode: bool = True):
        super().train(mode)
        if mode:
            self._openvino = {}  # converted from the weights of its time: training changes them
        return self

    def _to_eval(self) -> None:
        """eval() where needed: it walks all ~4000 modules of the paper preset, 3 ms a chunk."""
        if self.training:
            self.eval()

    def _runtime(self) -> OpenVINOCTVAM | None:
        """The backend that samples (None: the torch module), converted on first use. `auto` is measured
        when a checkpoint loads (`prepare_backend`); until then, as in training, whose weights change
        between evaluations, it samples in torch."""
        backend = self.config.inference_backend
        if backend == "auto":
            backend = self._chosen_backend or "torch"
        return self._backend(backend)

    def _backend(self, backend: str) -> OpenVINOCTVAM | None:
        if backend == "torch":
            return None
        precision = PRECISIONS[backend]
        if precision not in self._openvino:
            self._openvino[precision] = OpenVINOCTVAM(self.model, precision, graph_cache_root())
        return self._openvino[precision]

    def _choose_backend(self) -> str:
        """`inference_backend='auto'`: measure every backend this CPU can run on this checkpoint, keep the
        fastest (runtime/backend_choice.py) and say so in the log."""
        device, capabilities, flags = str(self.config.device or "cpu"), cpu_capabilities(), backend_choice.cpu_flags()
        int8_check = None  # read (from the Hub, for a Hub checkpoint) only where int8 could run fast
        if capabilities is not None and backend_choice.INT8_UNITS & flags:
            if not backend_choice.nncf_installed():
                int8_check = (False, "NNCF is not installed (pip install 'lerobot_policy_ctvam[openvino]')")
            else:
                int8_check = int8_success.verdict(self._checkpoint_source and int8_success.read(*self._checkpoint_source), self.model)
        backends, left_out = backend_choice.candidates(capabilities, device, self.config.inference_autocast_bf16, flags, int8_check)
        if backends == ["torch"]:
            logger.info("CT-VAM inference backend (auto): torch (%s).", "; ".join(left_out))
            return "torch"
        backend, why = backend_choice.choose(self._measure_backends(backends))
        # The chosen backend's graphs stay compiled; the others' go.
        self._openvino = {} if backend == "torch" else {PRECISIONS[backend]: self._openvino[PRECISIONS[backend]]}
        if "openvino_int8" in backends:
            why += f"; {int8_check[1]}"
        logger.info("CT-VAM inference backend (auto): %s%s", why, "".join(f"; not measured: {r}" for r in left_out))
        return backend

    def _measure_backends(self, backends: list[str]) -> list[backend_choice.Measured]:
        """Each backend's chunk at batch 1 on a blank observation and the same noise (`backend_choice.measure`)."""
        obs = self._blank_observation()
        noise = uniform_noise((1, self.config.chunk_size, self.action_dim))
        was_training = self.training
        self.eval()
        with torch.no_grad():
            measured = backend_choice.measure(lambda b: self.model.sample(obs, noise=noise.clone(), runtime=self._backend(b)), backends)
        self.train(was_training)
        return measured

    def _blank_observation(self) -> Observation:
        """A batch-1 observation of this policy's shapes (zeros), for conversions and timings."""
        size, t = self.config.image_size, self.config.n_obs_steps
        image = torch.zeros(1, t, 3, size, size)
        return Observation(
            primary=image, wrist=image if self.wrist_key else None, state=torch.zeros(1, t, self.state_dim),
            task_id=torch.zeros(1, dtype=torch.long),
        )

    @torch.no_grad()
    def prepare_backend(self) -> None:
        """Choose the backend (`auto`) and convert its graphs for one observation (batch 1) ahead of the
        first chunk."""
        if self.config.inference_backend == "auto" and self._chosen_backend is None:
            self._chosen_backend = self._choose_backend()
        self.eval()
        obs = self._blank_observation()
        self.model.sample(obs, noise=uniform_noise((1, self.config.chunk_size, self.action_dim)), runtime=self._runtime())

    def _starting_point(self, noise: Tensor | None, stacked: dict[str, Tensor]) -> Tensor:
        """The flow's start: `inference_noise_scale` x the given noise, or x a fresh U[-1, 1] draw."""
        if noise is None:
            noise = uniform_noise((stacked[OBS_STATE].shape[0], self.config.chunk_size, self.action_dim))
        return self.config.inference_noise_scale * noise.to(stacked[OBS_STATE].device)

    def _sample(self, stacked: dict[str, Tensor], noise: Tensor, join: Join | None = None) -> Tensor:
        with self._autocast():
            chunk = self.model.sample(self._observation(stacked), noise=noise, join=join, runtime=self._runtime())
            chunk = chunk.float()
        if not torch.isfinite(chunk).all():
            raise ValueError(
                f"CT-VAM's actions came out NaN or inf: the normalised '{OBS_STATE}' reaches "
                f"|x| = {stacked[OBS_STATE].abs().max().item():.3g} (about 1-5 on the training data). Check the "
                "state's units and order against the dataset this checkpoint was trained on."
            )
        return chunk

    # ----- LeRobot's RTC contract (lerobot-rollout --inference.type=rtc|remote, lerobot-policy-server) ------

    def supports_rtc(self) -> bool:
        return True

    def init_rtc_processor(self) -> None:
        """LeRobot calls this after setting `config.rtc_config`; "rtc" inpainting guides with it."""
        self.rtc_processor = RTCProcessor(
            self.config.rtc_config or RTCConfig(), trained_mode_supported=self.config.rtc_training_max_delay > 0
        )

    def validate_chunk_input_features(self, features) -> None:
        """lerobot-policy-server's check of the deployment's features (LeRobot `FeatureSpec`s) before it
        serves: the checkpoint's cameras and state by name, the state's size; cameras at any resolution,
        since the preprocessor resizes them to `image_size`."""
        offered = {feature.name: feature for feature in features}
        problems = []
        missing = [key for key in self._history_keys if key not in offered]
        unknown = sorted(set(offered) - set(self.config.input_features))
        if missing:
            problems.append(f"missing {missing}")
        if unknown:
            problems.append(f"features the checkpoint was not trained on {unknown}")
        state = offered.get(OBS_STATE)
        if state is not None and state.shape != (self.state_dim,):
            problems.append(f"'{OBS_STATE}' of shape {state.shape}, trained on ({self.state_dim},)")
        if problems:
            raise ValueError(
                f"The deployment's features do not fit this CT-VAM checkpoint: {'; '.join(problems)}. It takes "
                f"{self._history_keys} (cameras as rgb of any size); declare those names (a robot maps its own "
                "to them with lerobot-rollout's --rename_map)."
            )

    @torch.no_grad()
    def predict_action_chunk(
        self,
        batch: dict[str, Tensor],
        noise: Tensor | None = None,
        inference_delay: int | None = None,
        prev_chunk_left_over: Tensor | None = None,
        execution_horizon: int | None = None,
        inpainting: Inpainting | None = None,
        pinned: int | None = None,
        **kwargs,
    ) -> Tensor:
        """(B, H, d_a) normalised chunk from the current observation (history kept across calls).

        prev_chunk_left_over: the executing chunk's actions not yet executed (normalised, (T, d_a) or
            (B, T, d_a); index 0 is the action for this observation's step); the new chunk starts from them
            as `inpainting` says (default: LeRobot's RTC mode "trained" if the engine runs in it, else
            `config.inpainting`). LeRobot's engines (lerobot-rollout's RTC engine, lerobot-policy-server)
            pass T = their RTC execution horizon, a short leftover padded with its last action; rows past H
            are dropped.
        inference_delay: d, LeRobot's ceil(turnaround * fps), an int in [0, H): d - 1 or d actions execute
            while this chunk is computed. The joins fix those sure to run, d - 1 (1 at d = 1): the clean
            prefix of "trained", the leading actions FCI and hard inpainting fix (at least 1); RTC freezes d
            (default: the whole leftover).
        execution_horizon: RTC's guidance horizon (default `config.rtc_config.execution_horizon`).
        pinned: the leftover actions that execute while this chunk is computed, for a caller that knows
            the count (`AsyncChunkQueue`: all of its K_ov); None: from `inference_delay` as above.
        """
        called = time.perf_counter()
        self._to_eval()
        stacked = self._remember(batch)
        noise = self._starting_point(noise, stacked)
        join = join_for(
            inpainting or self._engine_join(), prev_chunk_left_over, noise, inference_delay, execution_horizon,
            self.rtc_processor, self.config.rtc_training_max_delay, pinned,
        )
        chunk = self._sample(stacked, noise, join)
        time.sleep(max(0.0, called + self.config.simulated_latency_s - time.perf_counter()))
        return chunk

    def _engine_join(self) -> Inpainting:
        """LeRobot's engines ask for trained prefix conditioning through their RTC config's mode."""
        rtc = self.config.rtc_config
        if rtc is not None and rtc.enabled and rtc.mode == "trained":
            return "trained"
        return self.config.inpainting

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None, **kwargs) -> Tensor:
        """One action (B, d_a) per call; a new chunk is sampled when the n_action_steps queue runs dry."""
        self._to_eval()
        stacked = self._remember(batch)
        if not self._action_queue:
            chunk = self._sample(stacked, self._starting_point(noise, stacked))[:, : self.config.n_action_steps]
            self._action_queue.extend(chunk.transpose(0, 1))
        return self._action_queue.popleft()

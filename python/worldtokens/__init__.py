"""World Tokens robot policies on any GPU backend through WebGPU.

    import worldtokens
    policy = worldtokens.Policy("my-policy.wt.safetensors")        # or Policy() for the built-in one
    actions = policy.act([primary, wrist], "put the bowl on the plate", state=state)   # (H, A) float32
    policy.infer({"observation/image": primary, "observation/wrist_image": wrist,
                  "observation/state": state, "prompt": "..."})                     # openpi's BasePolicy

Images are NumPy (H, W, 3) uint8 arrays, one per camera in the package's camera order
(`policy.metadata["cameras"]`). A step releases the GIL while the device works.
"""

import numpy as np

from ._worldtokens import Policy as _Policy
from ._worldtokens import __version__, load_image

__all__ = ["Policy", "load_image", "__version__", "ChunkedPolicy", "RealTimeController"]


_PREFIX_KEYS = ("prev_actions", "inference_delay", "prefix_horizon", "prefix_schedule", "max_guidance")


class Policy(_Policy):
    """A policy package on its own device thread.

    `Policy(path=None, adapter=None, dtype=None, software=False, seed=0)`: `path` is a package
    folder or a converted file (None: the built-in random-weight `small` policy); `adapter` a name
    substring; `dtype` the weight storage (bf16, f16, f32; int8 / int4 quantize while loading, a quantized file keeps its own); `software` picks lavapipe/llvmpipe/WARP;
    `seed` seeds the initial noise of steps that bring none.

    `act(images, instruction, state=None, noise=None, seed=None, unnorm_key=None, prev_actions=None,
    inference_delay=0, prefix_horizon=None, prefix_schedule="exp", max_guidance=5.0)` returns the
    (H, A) float32 actions (`prev_actions`: real-time chunking, `RealTimeController`); `act_batch([{"images": …, "instruction": …, "state": …, "seed": …}, …])` runs
    several observations as one batched step and returns (B, H, A), each row what `act` gives it; `timing` holds the last step's `infer_ms` and GPU regions; `metadata` describes
    the policy. `infer(obs)` / `reset()` follow openpi's `BasePolicy`, with the keys of openpi's
    LIBERO example unless `image_keys`, `state_key` and `prompt_key` are set on the instance.
    """

    state_key = "observation/state"
    prompt_key = "prompt"

    @property
    def image_keys(self):
        keys = self.__dict__.get("_image_keys")
        if keys is not None:
            return keys
        cams = self.metadata["cameras"]
        defaults = {1: ["observation/image"], 2: ["observation/image", "observation/wrist_image"]}
        if len(cams) not in defaults:
            raise ValueError(f"the policy has {len(cams)} cameras ({', '.join(cams)}); set policy.image_keys")
        return defaults[len(cams)]

    @image_keys.setter
    def image_keys(self, keys):
        self.__dict__["_image_keys"] = list(keys)

    def _observation(self, obs):
        """An openpi observation dict as `act_batch`'s keys."""
        missing = [k for k in [*self.image_keys, self.prompt_key] if k not in obs]
        if missing:
            raise KeyError(f"the observation lacks {missing}")
        state = obs.get(self.state_key)
        return {
            "images": [np.ascontiguousarray(obs[k], dtype=np.uint8) for k in self.image_keys],
            "instruction": str(obs[self.prompt_key]),
            "state": None if state is None else np.asarray(state, dtype=np.float32),
            "noise": obs.get("noise"),
            "unnorm_key": obs.get("unnorm_key"),
            # Real-time chunking's keys, as `serve` takes them.
            **{k: obs[k] for k in _PREFIX_KEYS if k in obs},
        }

    def infer(self, obs):
        """openpi's `BasePolicy.infer`: an observation dict in, `{"actions": (H, A), "policy_timing"}`
        out; a list of observation dicts runs as a batch (`act_batch`): actions (B, H, A)."""
        if isinstance(obs, (list, tuple)):
            actions = self.act_batch([self._observation(o) for o in obs])
            return {"actions": actions, "policy_timing": dict(self.timing)}
        o = self._observation(obs)
        actions = self.act(o.pop("images"), o.pop("instruction"), **o)
        return {"actions": actions, "policy_timing": dict(self.timing)}

    def reset(self):
        """The policy keeps no state between steps."""


from .lerobot import ChunkedPolicy  # noqa: E402  (needs Policy defined)
from .realtime import RealTimeController  # noqa: E402

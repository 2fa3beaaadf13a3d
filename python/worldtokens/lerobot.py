"""LeRobot's calling convention over a worldtokens policy.

LeRobot drives a policy with `select_action(batch)` once per control tick and `reset()` per
episode; chunked policies keep a queue of the last chunk's actions and predict a new chunk only
when it runs dry (`predict_action_chunk`). `ChunkedPolicy` does exactly that:

    from worldtokens import Policy, ChunkedPolicy
    policy = ChunkedPolicy(Policy("my-policy.wt.safetensors"),
                           image_keys=["observation.images.image", "observation.images.wrist_image"])
    policy.reset()
    action = policy.select_action(batch)          # (A,) float32, one per tick

Batches may hold NumPy arrays or torch tensors, with or without a leading batch dimension of 1;
images may be LeRobot's (C, H, W) floats in [0, 1] or (H, W, 3) uint8.
"""

from collections import deque

import numpy as np


def _numpy(x):
    if hasattr(x, "detach"):  # a torch tensor
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _image(x):
    a = _numpy(x)
    if a.ndim == 4:
        if a.shape[0] != 1:
            raise ValueError(f"one observation at a time (batch of 1), got an image batch of {a.shape[0]}")
        a = a[0]
    if a.ndim == 3 and a.shape[0] == 3 and a.shape[-1] != 3:
        a = np.transpose(a, (1, 2, 0))  # CHW -> HWC
    if a.dtype != np.uint8:
        a = np.clip(np.rint(a.astype(np.float32) * 255.0), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(a)


class ChunkedPolicy:
    """A queue of the chunk's actions, refilled from the policy when empty."""

    def __init__(self, policy, image_keys, state_key="observation.state", task_key="task", n_action_steps=None):
        self.policy = policy
        self.image_keys = list(image_keys)
        self.state_key = state_key
        self.task_key = task_key
        horizon = policy.metadata["action_horizon"]
        self.n_action_steps = horizon if n_action_steps is None else min(int(n_action_steps), horizon)
        self._queue = deque()

    def reset(self):
        """Forget the queued actions (call at the start of every episode)."""
        self._queue.clear()

    def predict_action_chunk(self, batch):
        """A fresh (H, A) chunk for this observation."""
        images = [_image(batch[k]) for k in self.image_keys]
        task = batch.get(self.task_key, "")
        if isinstance(task, (list, tuple)):
            task = task[0]
        state = batch.get(self.state_key)
        if state is not None:
            state = _numpy(state).astype(np.float32).reshape(-1)
        return self.policy.act(images, str(task), state=state)

    def select_action(self, batch):
        """The next action (A,), predicting a new chunk when the queue is empty."""
        if not self._queue:
            chunk = self.predict_action_chunk(batch)
            self._queue.extend(chunk[: self.n_action_steps])
        return self._queue.popleft()

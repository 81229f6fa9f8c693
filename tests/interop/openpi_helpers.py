"""openpi observations in LIBERO's layout, and the in-process batch of one that each equals."""

import numpy as np

from wamcore.protocol import ObservationBatch


def libero_obs(rng, size: int = 32, prompt: str = "put the bowl on the plate") -> dict:
    return {"observation/image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            "observation/wrist_image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            "observation/state": rng.standard_normal(8).astype(np.float32), "prompt": prompt}


def batch_of(obs: dict, episode: str, step: int) -> ObservationBatch:
    """What the server hands the policy for ``obs`` (one episode, one step)."""
    return ObservationBatch(instructions=[obs["prompt"]],
                            images={"main": np.stack([obs["observation/image"]]),
                                    "wrist": np.stack([obs["observation/wrist_image"]])},
                            state=np.stack([obs["observation/state"]]), episode_ids=[episode], steps=np.array([step]))

"""Training samples (o_t, A_t, F_t, S_t) from recorded episodes, in the model's batch format.

For frame t of an episode (frames at the policy rate, see episodes.py):
- o_t: the observation features of frame t, normalized by `processor.normalize_obs`,
- A_t: the commanded actions of frames t+1 .. t+H (the chunk the policy must produce at t),
- F_t, S_t: the hand forces and tactile readings of frames t+1 .. t+H (dream targets),
- pad_mask: True where t+k is past the last frame; those steps repeat the last frame.
Every frame but the last starts a sample.

`StepSampler` makes the batch order a pure function of (seed, step, rank), so a resumed run
reads exactly the batches the uninterrupted run would have read.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset, Sampler

from training.models.config import (
    ACT_KEYS,
    FUTURE_FORCE,
    FUTURE_TACTILE,
    OBS_HAND_FORCE,
    OBS_PROPRIO_BODY,
    OBS_PROPRIO_HAND,
    OBS_TACTILE,
    PAD_MASK,
    ModelConfig,
)

from .episodes import Episode
from .processor import STAT_KEYS, Stats, compute_stats, normalize_obs, normalize_targets
from .processor import tactile_to_unit as tactile_to_unit

OBS_ARRAYS = (OBS_PROPRIO_BODY, OBS_PROPRIO_HAND, OBS_HAND_FORCE, OBS_TACTILE)


def episode_stats(episodes: Sequence[Episode]) -> Stats:
    """Normalization statistics over every frame of `episodes` (the training split)."""
    return compute_stats(
        {k: [ep.arrays[k] for ep in episodes if k in ep.arrays] for k in STAT_KEYS}
    )


class ChunkDataset(Dataset[dict[str, Tensor]]):
    """Samples of every frame (but the last) of `episodes`, normalized with `stats`."""

    def __init__(self, episodes: Sequence[Episode], stats: Stats, config: ModelConfig) -> None:
        self.episodes = list(episodes)
        self.stats = stats
        self.config = config
        lengths = [len(ep) for ep in self.episodes]
        self.ep_index = np.repeat(np.arange(len(lengths)), [n - 1 for n in lengths])
        frames = [np.arange(n - 1) for n in lengths]
        self.frame_index = np.concatenate(frames) if frames else np.zeros(0, dtype=np.int64)
        needs_touch = config.touch_inputs or config.dreams
        for ep in self.episodes:
            if needs_touch and OBS_TACTILE not in ep.arrays:
                raise ValueError(f"{ep.source}: no tactile/force streams; touch models need them")

    def __len__(self) -> int:
        return len(self.ep_index)

    def __getitem__(self, j: int) -> dict[str, Tensor]:
        ep = self.episodes[int(self.ep_index[j])]
        a, t, H = ep.arrays, int(self.frame_index[j]), self.config.horizon
        n = len(ep)
        future = np.arange(t + 1, t + 1 + H)
        pad = future > n - 1
        future = np.minimum(future, n - 1)  # padding repeats the last frame
        keys = [*self.config.cameras, *(k for k in OBS_ARRAYS if k in a)]
        sample = normalize_obs({k: a[k][t] for k in keys}, self.stats, self.config)
        targets = {k: a[k][future] for k in ACT_KEYS}
        if self.config.dream_force:
            targets[FUTURE_FORCE] = a[OBS_HAND_FORCE][future]
        sample.update(normalize_targets(targets, self.stats))
        if self.config.dream_tactile != "none":
            sample[FUTURE_TACTILE] = tactile_to_unit(a[OBS_TACTILE][future])  # (H, 2, 1062)
        sample[PAD_MASK] = torch.from_numpy(pad)
        return sample


class StepSampler(Sampler[list[int]]):
    """Endless batches of indices: epoch e is a permutation seeded by (seed, e), split across
    ranks (rank r takes every world-th batch); iteration starts at batch `start_step`."""

    def __init__(
        self,
        n: int,
        batch_size: int,
        seed: int,
        start_step: int = 0,
        rank: int = 0,
        world: int = 1,
    ) -> None:
        self.n, self.batch_size, self.seed = n, batch_size, seed
        self.start_step, self.rank, self.world = start_step, rank, world
        self.per_epoch = n // (batch_size * world)  # batches per rank per epoch (drop last)
        if self.per_epoch < 1:
            raise ValueError(
                f"{n} samples are fewer than one batch of {batch_size} x {world} ranks; "
                "use more data or a smaller batch_size"
            )

    def batch(self, step: int) -> list[int]:
        epoch, i = divmod(step, self.per_epoch)
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
        perm = torch.randperm(self.n, generator=g)
        b = (i * self.world + self.rank) * self.batch_size
        return perm[b : b + self.batch_size].tolist()

    def __iter__(self) -> Iterator[list[int]]:
        step = self.start_step
        while True:
            yield self.batch(step)
            step += 1


def split_episodes(
    episodes: Sequence[Episode], val_fraction: float, seed: int
) -> tuple[list[Episode], list[Episode]]:
    """Hold out whole files, so that the episodes of a session file (near-identical
    neighbours) are all on one side: by a seeded shuffle of the files sorted by hash (a file's
    episodes in file order), each file that fits in what is left of round(val_fraction * n)
    episodes (at least one when n >= 2 and val_fraction > 0); if none fits, the smallest.
    With one episode per file this is round(val_fraction * n) episodes, as it always was;
    with one file, nothing is held out."""
    by_file: dict[str, list[Episode]] = {}
    for e in sorted(episodes, key=lambda e: e.sha256):
        by_file.setdefault(e.sha256, []).append(e)
    files = list(by_file.values())
    n = len(episodes)
    budget = min(n - 1, max(int(val_fraction > 0), round(val_fraction * n)))
    if budget <= 0 or len(files) < 2:
        return [e for f in files for e in f], []
    order = [int(i) for i in np.random.default_rng(seed).permutation(len(files))]
    val: set[int] = set()
    for i in order:
        if len(files[i]) <= budget:
            val.add(i)
            budget -= len(files[i])
    if not val:
        val.add(min(order, key=lambda i: len(files[i])))  # the first of the smallest
    return [e for i, f in enumerate(files) if i not in val for e in f], [
        e for i, f in enumerate(files) if i in val for e in f
    ]

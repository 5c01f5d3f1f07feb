"""The mapper's input: a batch of rays on the host."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RayBatch:
    """Rays in the world (map) frame, in the order a sequential mapper would apply them.

    origins:       [N, 3] float64, m. Ray start: the sensor position, or the primary sample for a secondary return.
    samples:       [N, 3] float64, m. Ray end (the lidar return).
    intensity:     [N] float32, sensor units.
    return_number: [N] uint8, 0 = primary return, >0 = secondary return (its origin is the previous return).
    time:          [N] float64, s (absolute), or None when the source has no per-point time.
    """

    origins: np.ndarray
    samples: np.ndarray
    intensity: np.ndarray
    return_number: np.ndarray
    time: np.ndarray | None = None

    def __post_init__(self):
        n = len(self.origins)
        object.__setattr__(self, "origins", np.ascontiguousarray(self.origins, np.float64).reshape(n, 3))
        object.__setattr__(self, "samples", np.ascontiguousarray(self.samples, np.float64).reshape(n, 3))
        object.__setattr__(self, "intensity", np.ascontiguousarray(self.intensity, np.float32).reshape(n))
        object.__setattr__(self, "return_number", np.ascontiguousarray(self.return_number, np.uint8).reshape(n))
        if self.time is not None:
            object.__setattr__(self, "time", np.ascontiguousarray(self.time, np.float64).reshape(n))

    def __len__(self) -> int:
        return len(self.origins)

    def slice(self, start: int, stop: int) -> "RayBatch":
        t = None if self.time is None else self.time[start:stop]
        return RayBatch(self.origins[start:stop], self.samples[start:stop], self.intensity[start:stop],
                        self.return_number[start:stop], t)

    @staticmethod
    def concatenate(batches: list["RayBatch"]) -> "RayBatch":
        if not batches:
            return RayBatch(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0))
        has_t = all(b.time is not None for b in batches)
        return RayBatch(np.concatenate([b.origins for b in batches]), np.concatenate([b.samples for b in batches]),
                        np.concatenate([b.intensity for b in batches]),
                        np.concatenate([b.return_number for b in batches]),
                        np.concatenate([b.time for b in batches]) if has_t else None)

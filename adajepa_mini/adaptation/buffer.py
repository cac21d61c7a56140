"""An episode's adaptation buffer: the executed transitions the adaptation loss is computed on.

``recent`` keeps the newest N transitions (one contiguous sequence of N + 1 frames), ``hard`` the N with
the highest loss after the last update (and always the newest), ``none`` only the newest.
"""
from __future__ import annotations

import math
from typing import Iterator

import torch
from torch import Tensor


class TransitionBuffer:
    """The segments of one episode: each a dict of frames or trunk features ``x`` (2, ...), raw proprio
    ``p`` (2, 4), the normalised action ``a`` and its ``score`` (segment loss, for the hard buffer)."""

    def __init__(self, kind: str, size: int):
        self.kind, self.size = kind, size
        self.items: list[dict] = []

    def __len__(self) -> int:
        return len(self.items)

    def __iter__(self) -> Iterator[dict]:
        return iter(self.items)

    def push(self, x: Tensor, p: Tensor, a: Tensor) -> None:
        """Add a transition, evicting by the buffer's rule."""
        seg = {"x": x, "p": p, "a": a, "score": math.inf}
        buf, N = self.items, self.size
        if self.kind == "none":
            buf.clear()
        elif self.kind == "recent" and len(buf) >= N:
            del buf[: len(buf) - N + 1]
        elif self.kind == "hard" and len(buf) >= N:  # drop the lowest-scored old segments
            for i in sorted(sorted(range(len(buf)), key=lambda i: buf[i]["score"])[: len(buf) - N + 1], reverse=True):
                del buf[i]
        buf.append(seg)

    def segments(self) -> tuple[Tensor, Tensor, Tensor]:
        """The buffer as segments: x (S, L, ...), proprio (S, L, 4), actions (S, L-1, A)."""
        buf = self.items
        if self.kind == "recent":  # one contiguous sequence of len(buf) + 1 frames
            x = torch.cat([buf[0]["x"][:1]] + [s["x"][1:] for s in buf])[None]
            p = torch.cat([buf[0]["p"][:1]] + [s["p"][1:] for s in buf])[None]
            return x, p, torch.stack([s["a"] for s in buf])[None]
        return (torch.stack([s["x"] for s in buf]), torch.stack([s["p"] for s in buf]),
                torch.stack([s["a"] for s in buf])[:, None])

    def rescore(self, scores: list[float]) -> None:
        """Set each segment's score (its loss after the update; the hard buffer keeps the highest)."""
        for s, score in zip(self.items, scores):
            s["score"] = score

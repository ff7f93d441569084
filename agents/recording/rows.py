"""The buffered weights of an ``mlp``-kind ensemble between flushes (:func:`agents.record`,
``weights="every"``): each update's parameters copied by one ``numpy.concatenate`` into a row
of a float32 block (made once per :data:`BLOCK_ROWS` updates), and taken at a flush as the
stored arrays ``w<i> [U, M, fan_in, fan_out]``, ``b<i> [U, M, fan_out]`` (the transposition
done there, in the flush's thread). The values are the parameters' own float32 bits."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

__all__ = ["WeightRows", "BLOCK_ROWS"]

BLOCK_ROWS = 256
"""Updates per block of buffered rows."""


class WeightRows:
    """The rows of ``linears`` (one list of ``nn.Linear`` per member, all of one shape), layer
    by layer: every member's weight ``[out, in]`` as torch keeps it, then every member's bias
    (a layer without bias: zeros, not buffered)."""

    def __init__(self, linears: Sequence[Sequence[nn.Linear]]):
        self.linears = [list(m) for m in linears]
        self.members = len(self.linears)
        layers = self.linears[0]
        self.params: list[torch.Tensor] = []
        self.layout: list[tuple[str, tuple[int, ...], int | None]] = []  # name, shape, offset
        offset = 0
        for i, x in enumerate(layers):
            fan_in, fan_out = int(x.in_features), int(x.out_features)
            self.params += [m[i].weight for m in self.linears]
            self.layout.append((f"w{i}", (self.members, fan_in, fan_out), offset))
            offset += self.members * fan_in * fan_out
            if x.bias is None:
                self.layout.append((f"b{i}", (self.members, fan_out), None))
            else:
                self.params += [m[i].bias for m in self.linears]
                self.layout.append((f"b{i}", (self.members, fan_out), offset))
                offset += self.members * fan_out
        self.size = offset
        self._views: list[np.ndarray] | None = None
        self._where: tuple[int, ...] | None = None
        self.blocks: list[np.ndarray] = []
        self.count = 0
        self._spare: list[np.ndarray] = []  # blocks a flush is done with, for the next rows

    def _sources(self) -> list[Any]:
        """Flat views of the parameters (made again when a storage moved: the optimiser
        updates them in place); on another device or dtype, float32 CPU copies."""
        where = tuple(p.data_ptr() for p in self.params)
        if where != self._where:
            self._where = where
            cpu = all(p.device.type == "cpu" and p.dtype == torch.float32 for p in self.params)
            self._views = ([p.detach().numpy().reshape(-1) for p in self.params] if cpu
                           else None)
        if self._views is not None:
            return self._views
        return [p.detach().to("cpu", torch.float32).numpy().reshape(-1) for p in self.params]

    def add(self) -> int:
        """Copy the parameters now into the next row; its index among the buffered rows."""
        block, row = divmod(self.count, BLOCK_ROWS)
        if block == len(self.blocks):  # a spare block's pages are already mapped: cheaper
            self.blocks.append(self._spare.pop() if self._spare
                               else np.empty((BLOCK_ROWS, self.size), np.float32))
        np.concatenate(self._sources(), out=self.blocks[block][row])
        self.count += 1
        return self.count - 1

    def take(self) -> tuple[list[np.ndarray], int]:
        """The buffered blocks and their row count, the buffer emptied."""
        taken = (self.blocks, self.count)
        self.blocks, self.count = [], 0
        return taken

    def arrays(self, taken: tuple[list[np.ndarray], int]) -> dict[str, np.ndarray]:
        """The stored arrays of ``taken`` rows: ``name -> [U, ...]`` (new arrays); the blocks
        are reused for later rows (call it once per :meth:`take`, after :meth:`finite_rows`)."""
        blocks, count = taken
        out = {}
        for name, shape, offset in self.layout:
            value = np.zeros((count, *shape), np.float32)
            out[name] = value
            if offset is None:
                continue
            size = int(np.prod(shape))
            for k, block in enumerate(blocks):
                start = k * BLOCK_ROWS
                n = min(BLOCK_ROWS, count - start)
                part = block[:n, offset:offset + size]
                if len(shape) == 3:  # torch's [out, in] -> the format's [fan_in, fan_out]
                    part = part.reshape(n, shape[0], shape[2], shape[1]).transpose(0, 1, 3, 2)
                else:
                    part = part.reshape(n, *shape)
                value[start:start + n] = part
        self._spare.extend(blocks)  # copied out: the training's thread may fill them again
        return out

    @staticmethod
    def finite_rows(taken: tuple[list[np.ndarray], int]) -> np.ndarray:
        """Per row, whether its sum is finite: every value of such a row is (a NaN or an
        infinity makes the sum non-finite; a sum that overflows is merely checked again)."""
        blocks, count = taken
        if not blocks:
            return np.zeros(0, bool)
        sums = np.concatenate([b.sum(axis=1) for b in blocks])[:count]
        return np.isfinite(sums)

"""The one-pass network (issue #24): one trunk pass per coarse node gives the eight fine values.

Today's path (:class:`~o3d_fluidsurf.model.network.FluidSDFNet`, head ``"stagger"``) runs
the network once per stagger, eight times per coarse node (docs/method.md §5). The
one-pass network sees every stagger's features at once and its last layer gives all
eight fine values: the 3-D analogue of sub-pixel convolution (ESPCN), with the
staggers as input channels (space-to-depth).

Conventions (the engine's, :func:`o3d_fluidsurf.engine.features.stagger_features`):

- **Stagger index** ``k = 4a + 2b + c`` for the stagger ``(a, b, c) ∈ {0, 1}³``, the order
  of ``np.ndindex(2, 2, 2)`` and of ``StaggeredFeatures.data[a, b, c]`` (:data:`STAGGERS`).
- **Input channel** ``k`` of a window is stagger ``(a, b, c)``'s cells ``n − 4 … n + 3``
  (cell ``c`` of that stagger is centred at ``c + ½ + (a, b, c)/2`` cell units), exactly
  the window that today's stagger-``k`` pass gives node ``n``
  (:func:`stagger_channels` gathers them with the same ``gather_boxes``).
  The coarse variant (``inputs=1``) has channel 0 only: stagger ``(0, 0, 0)``.
- **Output** ``k`` of node ``n`` is ``φ / Δx`` at fine node ``N = 2n + (a, b, c)``, world
  position ``(n + (a, b, c)/2)·Δx``; :func:`interleave` puts the eight outputs of every
  node on the fine lattice.

Only conv0's input width and linear2's output width differ from FluidSDFNet: the
trunk is the same (docs/method.md §4).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from o3d_fluidsurf.errors import ModelError
from o3d_fluidsurf.model.network import SHRINK, WINDOW, FluidSDFNet, SDFTrunk, head_rows, max_pool_2_stride_1
from o3d_fluidsurf.structures.blocks import BlockGrid

__all__ = [
    "HEADS",
    "HEAD_STAGGER",
    "HEAD_ONE_PASS",
    "HEAD_ONE_PASS_COARSE",
    "STAGGERS",
    "OnePassSDFNet",
    "head_of",
    "describe_head",
    "check_head",
    "interleave",
    "deinterleave",
    "stagger_channels",
    "one_pass_dense_macs",
    "FEATURE_MC",
    "FEATURE_DENSITY",
    "FEATURES_DEFAULT",
    "engine_features",
    "check_features",
    "features_of",
]

#: Head kinds (checkpoint metadata ``head``): today's per-stagger network (1 input, 1 output,
#: run once per stagger), the one-pass network on all eight staggers (8 inputs, 8 outputs),
#: and its coarse variant on stagger (0, 0, 0) only (1 input, 8 outputs).
HEAD_STAGGER = "stagger"
HEAD_ONE_PASS = "one_pass"
HEAD_ONE_PASS_COARSE = "one_pass_coarse"
HEADS = (HEAD_STAGGER, HEAD_ONE_PASS, HEAD_ONE_PASS_COARSE)

#: The staggers in channel / output order: ``STAGGERS[4a + 2b + c] == (a, b, c)``.
STAGGERS: tuple[tuple[int, int, int], ...] = tuple((a, b, c) for a in (0, 1) for b in (0, 1) for c in (0, 1))

_INPUTS = {HEAD_ONE_PASS: 8, HEAD_ONE_PASS_COARSE: 1}

#: Input features (checkpoint metadata ``features``, issue #25): ``m_c`` is SPEC §3's Shepard
#: feature; ``rho_R1.5`` the absolute-density channel (a Poly6 sum of support 1.5Δx, not
#: divided by ρ_p; :mod:`o3d_fluidsurf.engine.features`). A one-pass network's input channels
#: are the features in this order, each on the 8 staggers: channel ``8f + k`` is feature
#: ``f`` of stagger ``STAGGERS[k]`` (16 channels for ``("m_c", "rho_R1.5")``).
FEATURE_MC = "m_c"
FEATURE_DENSITY = "rho_R1.5"
#: What a checkpoint without a ``features`` field (every one before issue #25) was trained on.
FEATURES_DEFAULT: tuple[str, ...] = (FEATURE_MC,)
#: The feature sets the engine computes, per head.
_ENGINE_FEATURES: dict[str, tuple[tuple[str, ...], ...]] = {
    HEAD_STAGGER: (FEATURES_DEFAULT,),
    HEAD_ONE_PASS: (FEATURES_DEFAULT, (FEATURE_MC, FEATURE_DENSITY)),
    HEAD_ONE_PASS_COARSE: (FEATURES_DEFAULT,),
}


def engine_features(head: str) -> tuple[tuple[str, ...], ...]:
    """The input feature sets the engine computes for a network of ``head``."""
    if head not in _ENGINE_FEATURES:
        raise ModelError(f"unknown head {head!r}; heads: {', '.join(HEADS)}")
    return _ENGINE_FEATURES[head]


def _features_text(features: Sequence[str]) -> str:
    return "(" + ", ".join(repr(str(f)) for f in features) + ")"


def check_features(features: Sequence[str], head: str, where: str) -> tuple[str, ...]:
    """``features`` as a tuple, or one :class:`ModelError` naming them and what the engine computes for ``head``."""
    if isinstance(features, str) or not all(isinstance(f, str) for f in features):
        raise ModelError(f"{where}: input features must be a list of names, got {features!r}")
    got = tuple(features)
    allowed = engine_features(head)
    if got not in allowed:
        raise ModelError(
            f"{where} has input features {_features_text(got)}, but the engine computes "
            f"{' or '.join(_features_text(a) for a in allowed)} for head {head!r}"
        )
    return got


_DESCRIPTION = {
    HEAD_STAGGER: "one pass per stagger: 1 input channel, 1 output",
    HEAD_ONE_PASS: "one pass for all staggers: 8 input channels (the staggers), 8 fine outputs",
    HEAD_ONE_PASS_COARSE: "one pass on the coarse features: 1 input channel (stagger (0, 0, 0)), 8 fine outputs",
}


class OnePassSDFNet(SDFTrunk):
    """One-pass SDF network: the ``inputs`` staggers' 8³ windows → the 8 fine values ``φ/Δx``.

    Parameters
    ----------
    inputs : 8 per feature (every stagger, head ``"one_pass"``) or 1 (stagger (0, 0, 0) only,
        head ``"one_pass_coarse"``).
    channels : (C0, C1, C2, C3), widths of conv0..conv3.
    hidden : (H0, H1), widths of linear0 and linear1.
    features : the input features (:data:`FEATURES_DEFAULT`, or ``("m_c", "rho_R1.5")`` with
        ``inputs = 16``: channel ``8f + k`` is feature ``f`` of stagger ``STAGGERS[k]``).
    """

    outputs = 8

    def __init__(
        self,
        inputs: int = 8,
        channels: Sequence[int] = (16, 32, 32, 64),
        hidden: Sequence[int] = (64, 32),
        features: Sequence[str] = FEATURES_DEFAULT,
    ) -> None:
        feats = tuple(features)
        if int(inputs) not in (1, 8 * len(feats)):
            raise ModelError(
                f"a one-pass network on features {_features_text(feats)} has {8 * len(feats)} input channels "
                f"(the staggers of each feature) or 1 (coarse), got {inputs}"
            )
        checked = check_features(feats, HEAD_ONE_PASS if int(inputs) != 1 else HEAD_ONE_PASS_COARSE, "the network")
        super().__init__(int(inputs), self.outputs, channels, hidden)
        self.features = checked
        self.inputs = int(inputs)

    @property
    def head(self) -> str:
        """``"one_pass"`` (8 inputs per feature) or ``"one_pass_coarse"`` (1 input)."""
        return HEAD_ONE_PASS_COARSE if self.inputs == 1 else HEAD_ONE_PASS

    def dense_fine(self, cells: torch.Tensor) -> torch.Tensor:
        """:meth:`dense` on the fine lattice: ``(B, inputs, L, L, L)`` → ``(B, 2(L−7), 2(L−7), 2(L−7))``;
        fine point ``f`` is fine node ``f + 8`` of the block (coarse node ``u + 4`` is fine ``2u + 8``)."""
        return interleave(self.dense(cells))

    def dense_values(self, cells: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """:meth:`dense` for inference (not differentiable), the head only on the nodes of ``mask``.

        Parameters
        ----------
        cells : (B, inputs, L, L, L), float32 (or bfloat16 for a converted trunk,
            :func:`o3d_fluidsurf.model.inference.prepare_model`).
        mask : (B, L−7, L−7, L−7) bool or None: the coarse nodes to run the head on.

        Returns
        -------
        (B, 8, L−7, L−7, L−7) float32, or ``(mask.sum(), 8)`` float32 in the order of
        ``mask.nonzero()``; column ``k`` is fine node ``2n + STAGGERS[k]``.
        """
        x = F.relu(self.conv0(cells))
        x = F.relu(max_pool_2_stride_1(self.conv1(x)))
        x = F.relu(F.conv3d(x, self.conv2.weight, self.conv2.bias, dilation=2))
        x = F.relu(F.conv3d(x, self.conv3.weight, self.conv3.bias, dilation=2))
        x = x.movedim(1, -1)  # (B, n, n, n, C): channels last for the per-node head
        if mask is None:
            return self.mlp(x).float().movedim(-1, 1)
        x = x[mask]
        rows = x.shape[0]
        padded = head_rows(rows)  # few distinct row counts (oneDNN caches a primitive per shape)
        if padded != rows:
            x = torch.cat([x, x.new_zeros(padded - rows, x.shape[1])])
        return self.mlp(x)[:rows].float()


def interleave(values: torch.Tensor) -> torch.Tensor:
    """Eight outputs per coarse node → the fine lattice.

    ``(B, 8, n₁, n₂, n₃)`` → ``(B, 2n₁, 2n₂, 2n₃)`` with ``fine[:, 2u + a, 2v + b, 2w + c] =
    values[:, 4a + 2b + c, u, v, w]`` (a view and one copy; differentiable).
    """
    b, k, n1, n2, n3 = values.shape
    if k != 8:
        raise ModelError(f"interleave needs 8 values per node (one per stagger), got {k}")
    return values.reshape(b, 2, 2, 2, n1, n2, n3).permute(0, 4, 1, 5, 2, 6, 3).reshape(b, 2 * n1, 2 * n2, 2 * n3)


def deinterleave(fine: torch.Tensor) -> torch.Tensor:
    """The inverse of :func:`interleave`: ``(B, 2n₁, 2n₂, 2n₃)`` → ``(B, 8, n₁, n₂, n₃)``."""
    b, f1, f2, f3 = fine.shape
    if f1 % 2 or f2 % 2 or f3 % 2:
        raise ModelError(f"a fine lattice of whole coarse nodes has even edges, got {tuple(fine.shape[1:])}")
    n1, n2, n3 = f1 // 2, f2 // 2, f3 // 2
    return fine.reshape(b, n1, 2, n2, 2, n3, 2).permute(0, 2, 4, 6, 1, 3, 5).reshape(b, 8, n1, n2, n3)


class _Staggered(Protocol):
    """What :func:`stagger_channels` needs of ``StaggeredFeatures`` (the engine's; the model layer
    does not import the engine)."""

    def stagger(self, abc: tuple[int, int, int]) -> BlockGrid: ...


def stagger_channels(feats: _Staggered, lows: np.ndarray, size: int, inputs: int = 8) -> np.ndarray:
    """The one-pass network's input boxes: channel ``k`` is stagger ``STAGGERS[k]``'s box.

    Parameters
    ----------
    feats : the ``StaggeredFeatures`` of :func:`o3d_fluidsurf.engine.features.stagger_features`.
    lows : (T, 3) int64, each box's lowest cell (the same on every stagger: stagger
        ``(a, b, c)``'s cell ``c`` is centred at ``c + ½ + (a, b, c)/2``).
    size : cells per axis of a box; inputs : 8, or 1 for the coarse variant.

    Returns
    -------
    (T, inputs, size, size, size) float32: channel ``k`` is exactly (bit for bit)
    ``feats.stagger(STAGGERS[k]).gather_boxes(lows, size)``, what today's stagger-``k``
    pass reads.
    """
    if int(inputs) not in (1, 8):
        raise ModelError(f"inputs must be 8 (the staggers) or 1 (coarse), got {inputs}")
    lows = np.asarray(lows, np.int64).reshape(-1, 3)
    out = np.empty((lows.shape[0], int(inputs), size, size, size), np.float32)
    for k in range(int(inputs)):
        out[:, k] = feats.stagger(STAGGERS[k]).gather_boxes(lows, size)
    return out


def head_of(model: nn.Module) -> str:
    """The head kind of a network: ``"stagger"`` for :class:`FluidSDFNet`, ``"one_pass"`` or
    ``"one_pass_coarse"`` for :class:`OnePassSDFNet`."""
    if isinstance(model, OnePassSDFNet):
        return model.head
    if isinstance(model, FluidSDFNet):
        return HEAD_STAGGER
    raise ModelError(f"not an o3d_fluidsurf network: {type(model).__name__}")


def describe_head(head: str) -> str:
    """``'one_pass' (one pass for all staggers: …)``, for messages."""
    return f"{head!r} ({_DESCRIPTION.get(head, 'unknown head')})"


def check_head(got: str, want: str | Sequence[str] | None, where: str) -> None:
    """Raise one :class:`ModelError` naming both heads when ``got`` is not (one of) ``want``.

    ``want`` None accepts every head.
    """
    if want is None:
        return
    allowed = (want,) if isinstance(want, str) else tuple(want)
    for w in allowed:
        if w not in HEADS:
            raise ModelError(f"unknown head {w!r}; heads: {', '.join(HEADS)}")
    if got not in allowed:
        wanted = " or ".join(describe_head(w) for w in allowed)
        raise ModelError(f"{where} has head {describe_head(got)}, but this caller expects head {wanted}")


def inputs_of_head(head: str, features: Sequence[str] = FEATURES_DEFAULT) -> int:
    """Input channels of a one-pass head on ``features``: 8 per feature, or 1 (coarse)."""
    if head not in _INPUTS:
        raise ModelError(f"{head!r} is no one-pass head ({HEAD_ONE_PASS}, {HEAD_ONE_PASS_COARSE})")
    return _INPUTS[head] * (len(tuple(features)) if head == HEAD_ONE_PASS else 1)


def features_of(model: nn.Module) -> tuple[str, ...]:
    """The input features of a network (:data:`FEATURES_DEFAULT` for a :class:`FluidSDFNet`)."""
    if isinstance(model, OnePassSDFNet):
        return model.features
    head_of(model)  # a foreign module: one ModelError
    return FEATURES_DEFAULT


def one_pass_dense_macs(
    inputs: int, channels: Sequence[int], hidden: Sequence[int], box: Sequence[int]
) -> dict[str, int]:
    """Multiply-adds of each layer of :meth:`OnePassSDFNet.dense` on one box of cells (as
    :func:`o3d_fluidsurf.model.network.dense_macs`, with conv0's ``inputs`` and linear2's 8
    outputs); the box gives ``Π (L − 7)`` coarse nodes, 8 fine values each."""
    from o3d_fluidsurf.model.network import dense_macs

    sizes = [int(v) for v in box]
    if len(sizes) != 3 or min(sizes) < WINDOW:
        raise ModelError(f"box must be 3 cell counts of at least {WINDOW}, got {tuple(box)}")
    macs = dense_macs(channels, hidden, sizes)
    macs["conv0"] *= int(inputs)
    macs["linear2"] *= 8
    assert SHRINK == WINDOW - 1
    return macs

"""Checkpoints: save, load and validate model files; the shipped weights."""

from __future__ import annotations

import copy
import functools
import hashlib
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal, overload

import torch

from o3d_fluidsurf.errors import ModelError
from o3d_fluidsurf.model import registry
from o3d_fluidsurf.model.network import FORMAT, FORMAT_VERSION, FluidSDFNet
from o3d_fluidsurf.model.one_pass import (
    FEATURES_DEFAULT,
    HEAD_STAGGER,
    HEADS,
    OnePassSDFNet,
    check_features,
    check_head,
    features_of,
    head_of,
    inputs_of_head,
)

#: Format version of one-pass checkpoints (issue #24): version 1 plus ``head`` and
#: ``inputs``, and (issue #25) ``features``, the input features in channel order (absent:
#: ``("m_c",)``, what every earlier checkpoint was trained on). Per-stagger networks are
#: still written as version 1 (no ``head`` key: it means ``"stagger"``), so every earlier
#: release reads them; this library reads both.
FORMAT_VERSION_HEAD = 2
_VERSIONS = (FORMAT_VERSION, FORMAT_VERSION_HEAD)

Network = FluidSDFNet | OnePassSDFNet


def save_checkpoint(model: Network, path: str | os.PathLike[str], metadata: Mapping[str, Any] | None = None) -> Path:
    """Write ``model`` with its widths (and, for a one-pass network, its head, input channels
    and input features: format version 2) and ``metadata`` (str/number/bool/list values) atomically."""
    path = Path(path)
    meta = dict(metadata or {})
    _check_plain(meta, "metadata")
    head = head_of(model)
    payload: dict[str, Any] = {"format": FORMAT, "version": FORMAT_VERSION}
    if head != HEAD_STAGGER:
        payload.update(version=FORMAT_VERSION_HEAD, head=head, inputs=int(model.conv0.in_channels))
        if features_of(model) != FEATURES_DEFAULT:  # absent means m_c: files every release reads
            payload["features"] = list(features_of(model))
    payload.update(
        {
            "channels": list(model.channels),
            "hidden": list(model.hidden),
            "metadata": meta,
            "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        }
    )
    from o3d_fluidsurf.formats.atomic import atomic_output
    from o3d_fluidsurf.formats.checks import check_zip_file

    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(path, verify=check_zip_file) as tmp:  # torch.save writes a zip archive
        torch.save(payload, tmp)
    return path


def _check_plain(value: Any, where: str) -> None:
    if isinstance(value, Mapping):
        for k, v in value.items():
            if not isinstance(k, str):
                raise ModelError(f"{where} keys must be strings, got {k!r}")
            _check_plain(v, f"{where}[{k!r}]")
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _check_plain(v, f"{where}[{i}]")
    elif not (value is None or isinstance(value, (str, int, float, bool))):
        raise ModelError(f"{where} must hold only str, numbers, bools, lists and dicts, got {type(value).__name__}")


@overload
def load_checkpoint(
    path: str | os.PathLike[str], head: Literal["stagger"] = ...
) -> tuple[FluidSDFNet, dict[str, Any]]: ...
@overload
def load_checkpoint(
    path: str | os.PathLike[str], head: str | tuple[str, ...] | None
) -> tuple[Network, dict[str, Any]]: ...
def load_checkpoint(
    path: str | os.PathLike[str], head: str | tuple[str, ...] | None = HEAD_STAGGER
) -> tuple[Network, dict[str, Any]]:
    """Read a checkpoint written by :func:`save_checkpoint` → ``(model in eval mode, metadata)``.

    ``head`` is the head kind the caller can run (``"stagger"``, ``"one_pass"``,
    ``"one_pass_coarse"``, a tuple of them, or None for any); a file of another head is
    refused with one error naming both. Version-1 files (every checkpoint before issue
    #24) are ``"stagger"`` networks. ``metadata["head"]`` is the file's head and
    ``metadata["features"]`` its input features (a list; ``["m_c"]`` when the file has none).

    Raises
    ------
    ModelError
        The file is missing, is not a torch file, is not one of ours, its weights do not
        match its widths, or its head is not ``head``.
    """
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"model file not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for corrupt/pickled-code files
        raise ModelError(
            f"{path} is not a readable o3d_fluidsurf model file ({type(exc).__name__}: {exc})".split("\n")[0]
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ModelError(f"{path} is not an o3d_fluidsurf model file (no '{FORMAT}' header)")
    version = payload.get("version")
    if version not in _VERSIONS:
        raise ModelError(
            f"{path} has model format version {version!r}; this library reads {' and '.join(map(str, _VERSIONS))}"
        )
    got = HEAD_STAGGER if version == FORMAT_VERSION else payload.get("head")
    if got not in HEADS or (got == HEAD_STAGGER) != (version == FORMAT_VERSION):
        raise ModelError(f"{path} has an unknown network head {got!r}; this library reads {', '.join(HEADS)}")
    check_head(str(got), head, str(path))
    features = check_features(payload.get("features", list(FEATURES_DEFAULT)), str(got), str(path))
    try:
        model: Network
        if got == HEAD_STAGGER:
            model = FluidSDFNet(payload["channels"], payload["hidden"])
        else:
            if int(payload["inputs"]) != inputs_of_head(str(got), features):
                raise ModelError(f"{path}: head {got!r} with {payload['inputs']} input channels")
            model = OnePassSDFNet(int(payload["inputs"]), payload["channels"], payload["hidden"], features)
        model.load_state_dict(payload["state_dict"], strict=True)
    except (KeyError, RuntimeError, TypeError) as exc:
        raise ModelError(f"{path}: weights do not match the stored widths ({str(exc).splitlines()[0]})") from None
    model.eval()
    meta = dict(payload.get("metadata") or {})
    meta.setdefault("sha256", hashlib.sha256(path.read_bytes()).hexdigest())
    meta["head"] = str(got)
    meta["features"] = list(features)
    return model, meta


@functools.lru_cache(maxsize=8)
def _shipped_model(path: str) -> Network:
    return load_checkpoint(path, None)[0]


def default_model_path() -> Path:
    """Path of the default shipped model (``registry.DEFAULT``; it may be missing in a bare checkout)."""
    return registry.weights_dir() / registry.MODELS[registry.DEFAULT].file


@overload
def load_model(
    model: "FluidSDFNet | OnePassSDFNet | str | os.PathLike[str] | None" = None, head: Literal["stagger"] = ...
) -> FluidSDFNet: ...
@overload
def load_model(
    model: "FluidSDFNet | OnePassSDFNet | str | os.PathLike[str] | None", head: str | tuple[str, ...] | None
) -> Network: ...
def load_model(
    model: "FluidSDFNet | OnePassSDFNet | str | os.PathLike[str] | None" = None,
    head: str | tuple[str, ...] | None = HEAD_STAGGER,
) -> Network:
    """Resolve the ``model`` argument of :func:`reconstruct` to a network in eval mode.

    Parameters
    ----------
    model : FluidSDFNet or OnePassSDFNet (returned as is); a shipped model's name
        (:data:`o3d_fluidsurf.model.registry.MODELS` and its aliases: ``"fast"``,
        ``"reference"``, ``"v1"``, ``"default"``); a path to a model file (a str that is
        no name is a path); or None, the default member.
    head : the head kind(s) the caller runs (default ``"stagger"``: the engine's
        per-stagger path, the only one it has today); None: any.

    Raises
    ------
    ModelError
        An unknown name; a file that is missing, corrupt, not one of ours or whose weights
        do not match its widths; a shipped file that does not match its sha256; a network
        whose head is not ``head`` (the message names both). The message names the choices.
    """
    if isinstance(model, (FluidSDFNet, OnePassSDFNet)):
        check_head(head_of(model), head, f"the {type(model).__name__} given")
        return model
    path, shipped = registry.resolve(model)  # names, None and paths; unknown → ModelError
    if shipped is not None:
        check_head(shipped.head, head, f"the shipped model {shipped.name!r}")
        # read once per process; a copy per call, so moving it to a device (reconstruct
        # does) never changes what the next call gets
        return copy.deepcopy(_shipped_model(str(path)))
    try:
        return load_checkpoint(path, head)[0]
    except ModelError as exc:
        raise ModelError(
            f"{exc}; choose one of the shipped models ({registry.choices_text()}) or a model file written by "
            "save_checkpoint"
        ) from None

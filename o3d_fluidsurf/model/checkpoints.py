"""Checkpoints: save, load and validate model files; the shipped weights."""

from __future__ import annotations

import copy
import functools
import hashlib
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from o3d_fluidsurf.errors import ModelError
from o3d_fluidsurf.model import registry
from o3d_fluidsurf.model.network import FORMAT, FORMAT_VERSION, FluidSDFNet


def save_checkpoint(
    model: FluidSDFNet, path: str | os.PathLike[str], metadata: Mapping[str, Any] | None = None
) -> Path:
    """Write ``model`` with its widths and ``metadata`` (str/number/bool/list values) atomically."""
    path = Path(path)
    meta = dict(metadata or {})
    _check_plain(meta, "metadata")
    payload = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "channels": list(model.channels),
        "hidden": list(model.hidden),
        "metadata": meta,
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
    }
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


def load_checkpoint(path: str | os.PathLike[str]) -> tuple[FluidSDFNet, dict[str, Any]]:
    """Read a checkpoint written by :func:`save_checkpoint` → ``(model in eval mode, metadata)``.

    Raises
    ------
    ModelError
        The file is missing, is not a torch file, is not one of ours, or its weights do
        not match its widths.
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
    if payload.get("version") != FORMAT_VERSION:
        raise ModelError(
            f"{path} has model format version {payload.get('version')!r}; this library reads {FORMAT_VERSION}"
        )
    try:
        model = FluidSDFNet(payload["channels"], payload["hidden"])
        model.load_state_dict(payload["state_dict"], strict=True)
    except (KeyError, RuntimeError, TypeError) as exc:
        raise ModelError(f"{path}: weights do not match the stored widths ({str(exc).splitlines()[0]})") from None
    model.eval()
    meta = dict(payload.get("metadata") or {})
    meta.setdefault("sha256", hashlib.sha256(path.read_bytes()).hexdigest())
    return model, meta


@functools.lru_cache(maxsize=8)
def _shipped_model(path: str) -> FluidSDFNet:
    return load_checkpoint(path)[0]


def default_model_path() -> Path:
    """Path of the default shipped model (``registry.DEFAULT``; it may be missing in a bare checkout)."""
    return registry.weights_dir() / registry.MODELS[registry.DEFAULT].file


def load_model(model: "FluidSDFNet | str | os.PathLike[str] | None" = None) -> FluidSDFNet:
    """Resolve the ``model`` argument of :func:`reconstruct` to a network in eval mode.

    Parameters
    ----------
    model : FluidSDFNet (returned as is); a shipped model's name
        (:data:`o3d_fluidsurf.model.registry.MODELS` and its aliases: ``"fast"``,
        ``"reference"``, ``"v1"``, ``"default"``); a path to a model file (a str that is
        no name is a path); or None, the default member.

    Raises
    ------
    ModelError
        An unknown name; a file that is missing, corrupt, not one of ours or whose weights
        do not match its widths; a shipped file that does not match its sha256. The
        message names the choices.
    """
    if isinstance(model, FluidSDFNet):
        return model
    path, shipped = registry.resolve(model)  # names, None and paths; unknown → ModelError
    if shipped is not None:
        # read once per process; a copy per call, so moving it to a device (reconstruct
        # does) never changes what the next call gets
        return copy.deepcopy(_shipped_model(str(path)))
    try:
        return load_checkpoint(path)[0]
    except ModelError as exc:
        raise ModelError(
            f"{exc}; choose one of the shipped models ({registry.choices_text()}) or a model file written by "
            "save_checkpoint"
        ) from None

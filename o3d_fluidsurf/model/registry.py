"""The shipped models: names → weight files in ``weights/``, their widths, hashes and what they are.

``reconstruct(..., model=NAME)``, ``load_model(NAME)`` and the command line's
``--model NAME`` look names up here (:func:`resolve`); anything else given as a string
is a path to a model file. A name is either a member (:data:`MODELS`) or an alias of
one (:data:`ALIASES`: ``"reference"``, ``"fast"``, ``"default"``). ``model=None`` means
:data:`DEFAULT`.

Every entry is backed by a model card entry in ``training/MODEL_CARD.md`` (data spec,
recipe, seed, hashes, wall time, machine); the sha256 below is checked when the file is
read, so a damaged install is refused instead of producing a wrong surface.

This module imports only the standard library (the command line lists the names in
``--help`` without loading torch).
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from o3d_fluidsurf.errors import ModelError

__all__ = [
    "ALIASES",
    "DEFAULT",
    "MODELS",
    "ModelEntry",
    "choices_text",
    "entry",
    "is_name",
    "names",
    "resolve",
    "weights_dir",
]


@dataclass(frozen=True)
class ModelEntry:
    """One shipped model.

    name : the member's name. file : its file in ``o3d_fluidsurf/model/weights/``.
    channels, hidden : the widths (conv0..conv3, linear0..linear1). sha256 : of the file.
    description : one line: data, recipe, what it is for. head : the network's head kind
    (``"stagger"``: one pass per stagger, every member so far; ``"one_pass"`` /
    ``"one_pass_coarse"``: :mod:`o3d_fluidsurf.model.one_pass`), as in the file's metadata.
    """

    name: str
    file: str
    channels: tuple[int, int, int, int]
    hidden: tuple[int, int]
    sha256: str
    description: str
    head: str = "stagger"


#: Widths ``(channels, hidden)`` of the members: the paper's, three quarters and half of them.
REFERENCE_WIDTHS = ((16, 32, 32, 64), (64, 32))
W12_WIDTHS = ((12, 24, 24, 48), (48, 24))
HALF_WIDTHS = ((8, 16, 16, 32), (32, 16))

_V2 = "v2 family, {}: data_specs/v2_small.yaml{} (training/MODEL_CARD.md)"


_ONEPASS = (
    "one-pass family (issue #24), {}: data_specs/onepass_small.yaml (fine targets), {:,} steps, "
    "cosine from 1e-3, K on the 6³ fine lattice, seed 0 (training/MODEL_CARD.md)"
)


def _member(
    name: str,
    widths: tuple[tuple[int, int, int, int], tuple[int, int]],
    sha256: str,
    description: str,
    head: str = "stagger",
) -> ModelEntry:
    """The entry of member ``name`` (weight file ``NAME.pt``, the first model's ``default.pt``)."""
    file = "default.pt" if name == "v1" else f"{name}.pt"
    return ModelEntry(name, file, widths[0], widths[1], sha256, description, head)


#: The members, in order from the reference widths to the cheapest.
MODELS: dict[str, ModelEntry] = {
    e.name: e
    for e in (
        _member(
            "v1",
            REFERENCE_WIDTHS,
            "2a5f561f8dc68999d344afbcc2dad95971167465d61160366a7890da096ebfbe",
            "the first shipped model: reference widths trained on data_specs/cpu_small.yaml "
            "(about 15 % of the paper's data; training/MODEL_CARD.md)",
        ),
        _member(
            "v2-reference",
            REFERENCE_WIDTHS,
            "f400fa8213030a4debda6cc6a3a8fd4ae31723d683c88ce300da50e0fc8cf4d5",
            _V2.format(
                "reference widths",
                " (deformed, thin and sparse strategies added), 3,000 steps, cosine from 1e-3, seed 0",
            ),
        ),
        _member(
            "v2-ft",
            REFERENCE_WIDTHS,
            "27da29e2ba66d4b0fa82710d760ee44c852860dcf3680ce63349bb2f7f1fd7fc",
            "v2 family, reference widths: v1 fine-tuned on data_specs/v2_small.yaml, 6,000 steps, "
            "cosine from 3e-4, seed 1 (training/MODEL_CARD.md)",
        ),
        _member(
            "v2-half",
            HALF_WIDTHS,
            "beb7a3ed3eacf4e9d8af7d3299bebb7e7e9d1d918258377c432d184545aa6f90",
            _V2.format("half widths", ", 7,500 steps, cosine from 1e-3, seed 0"),
        ),
        _member(
            "v2-w12",
            W12_WIDTHS,
            "5243e3247c16685a1ca1c9c5d9c3ab175621a50671aae920c4c595bb1bfabbc4",
            _V2.format("three-quarter widths", ", 4,500 steps, cosine from 1e-3, seed 0"),
        ),
        _member(
            "onepass-reference",
            REFERENCE_WIDTHS,
            "1a6aa10c3f63d57da868234640b3388a683f20bfde61e1acedc3ad4b38f3a1d2",
            _ONEPASS.format("reference widths, 8 input channels (the staggers), 8 fine outputs", 3500),
            "one_pass",
        ),
        _member(
            "onepass-half",
            HALF_WIDTHS,
            "016c1033ac6d5ec66de25bcc82f563c0f2481b92b4e28b167a841960988a509a",
            _ONEPASS.format("half widths, 8 input channels (the staggers), 8 fine outputs", 5500),
            "one_pass",
        ),
        _member(
            "onepass-coarse",
            REFERENCE_WIDTHS,
            "e4eaec6e6e0078f840487aae9042da947d292a9ff30af5df2f33f732f6c9d3a6",
            _ONEPASS.format(
                "reference widths, 1 input channel (coarse features, stagger (0, 0, 0)), 8 fine outputs", 2800
            ),
            "one_pass_coarse",
        ),
        _member(
            "spray-ft",
            REFERENCE_WIDTHS,
            "879b65c891e2bf5958921f0218cf8de7e25a3147a96f4e64743b511022d14266",
            "issue #25, reference widths, 16 input channels (m_c and the absolute-density channel rho_R1.5 "
            "of the 8 staggers), 8 fine outputs: onepass-reference fine-tuned on data_specs/spray_small.yaml, "
            "400 steps, cosine from 3e-4, seed 0; fails the issue's gates (training/MODEL_CARD.md)",
            "one_pass",
        ),
    )
}

#: Role names → members. "reference" is the paper's widths trained on the v2 data (the
#: better of the two such members, v2-ft), "fast" the cheapest member shipped.
ALIASES: dict[str, str] = {
    "reference": "v2-ft",
    "fast": "v2-half",
}

#: The member ``model=None`` (and ``"default"``) means.
#: The default is the fastest member that passes every gate of issue #24 at the report's
#: full size (docs/results.md, "Gates for the default"): v2-ft, at 1.46x v1's jitter
#: (gate 1.5x) and +9.3 % torus RMS (gate +10 %); no one-pass member passes (their jitter).
#: ``model="v1"`` still gives the first model, unchanged.
DEFAULT = "v2-ft"


def weights_dir() -> Path:
    """The folder of the shipped weight files (inside the installed package)."""
    return Path(str(resources.files("o3d_fluidsurf.model") / "weights"))


def names() -> list[str]:
    """Every name :func:`resolve` accepts: the members, then the aliases and ``"default"``."""
    return [*MODELS, *ALIASES, "default"]


def _target(name: str) -> str:
    if name == "default":
        return DEFAULT
    return ALIASES.get(name, name)


def choices_text() -> str:
    """The accepted names, aliases with their member, for error messages and ``--help``."""
    parts = [*MODELS]
    parts += [f"{a} (= {_target(a)})" for a in [*ALIASES, "default"]]
    return ", ".join(parts)


def entry(name: str) -> ModelEntry:
    """The member a name or alias stands for.

    Raises
    ------
    ModelError
        ``name`` is no member and no alias; the message lists the choices.
    """
    if not isinstance(name, str):
        raise ModelError(f"a model name must be a str, got {type(name).__name__}")
    member = _target(name)
    if member not in MODELS:
        raise ModelError(
            f"unknown model {name!r}; choose one of the shipped models ({choices_text()}) or give a model file's path"
        )
    return MODELS[member]


def is_name(value: object) -> bool:
    """Whether ``value`` is a str naming a member, an alias or ``"default"``."""
    return isinstance(value, str) and (value == "default" or value in MODELS or value in ALIASES)


def resolve(value: str | os.PathLike[str] | None) -> tuple[Path, ModelEntry | None]:
    """Where the model ``value`` names lies: ``(file, entry)``; entry is None for a path.

    ``None`` and the names of :func:`names` resolve to the shipped file (which must be
    there and match its sha256); any other str or path must be an existing file (its
    contents are checked when it is read, by ``load_checkpoint``).

    Raises
    ------
    ModelError
        A shipped file is missing or altered; a path is no file; a bare word that is no
        name (``"fastest"``) and no file. Every message lists the choices.
    """
    if value is None:
        value = "default"
    if isinstance(value, str) and is_name(value):
        e = entry(value)
        path = weights_dir() / e.file
        if not path.is_file():
            raise ModelError(f"the shipped model {e.name!r} is missing ({path}); reinstall o3d_fluidsurf")
        digest = _sha256(path)
        if digest != e.sha256:
            raise ModelError(
                f"the shipped model {e.name!r} ({path}) does not match its sha256 "
                f"({digest[:12]}… instead of {e.sha256[:12]}…); reinstall o3d_fluidsurf"
            )
        return path, e
    if not isinstance(value, (str, os.PathLike)):
        raise ModelError(
            f"model must be a FluidSDFNet, a shipped model's name ({choices_text()}), a path or None, "
            f"got {type(value).__name__}"
        )
    path = Path(value)
    if not path.is_file():
        what = "unknown model" if isinstance(value, str) and os.sep not in value and "." not in value else "model file"
        raise ModelError(
            f"{what} {os.fspath(value)!r} not found; choose one of the shipped models ({choices_text()}) "
            "or give an existing model file's path"
        )
    return path, None


_HASHES: dict[tuple[str, int, int], str] = {}


def _sha256(path: Path) -> str:
    """sha256 of a file, remembered per (path, size, mtime) so repeated loads hash once."""
    st = path.stat()
    key = (str(path), st.st_size, st.st_mtime_ns)
    if key not in _HASHES:
        _HASHES[key] = hashlib.sha256(path.read_bytes()).hexdigest()
    return _HASHES[key]

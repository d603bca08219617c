"""Reading, checking and converting checkpoints in the authors' key layout (spec section 8).

A checkpoint is one state dict with keys ``raft.model.*`` (the RAFT flow network) and the
stereo network's ``fnet.*`` / ``update_block.*``. :data:`CHECKPOINT_PARTS` is the one mapping
table between that layout and this library's modules; every other key name is the module
tree's own, and loading is strict.

Networks trained by this library are saved by :func:`save_trained_weights` as ``.safetensors``
files of the ``bidastereo-trained`` format: the stereo network only (same key layout, no
``raft.model.*``), and string metadata in the safetensors header that
:func:`read_trained_metadata` reads back:

``format``          ``"bidastereo-trained"``
``format_version``  ``"1"``
``config``          JSON of ``BiDAStereoConfig.to_dict()``: the architecture to build
``flow``            the flow backend the network was trained with (the model's default)
``recommended``     JSON object of inference settings (keys among :data:`RECOMMENDED_KEYS`)
``metadata``        JSON object, free-form: recipe, steps, data, measured quality
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import struct
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save
from torch import Tensor, nn

from .config import BiDAStereoConfig
from .errors import CheckpointError, InputError
from .atomic import check_output_path, write_bytes_atomically
from .inference.settings import DEFAULT_SETTINGS, check_settings

if TYPE_CHECKING:
    from .network import BiDAStereoNet

#: Checkpoint key prefix -> the part of the model it belongs to (the rest of the key is the
#: part's own ``state_dict`` key). The empty prefix takes every key no other prefix claims.
CHECKPOINT_PARTS: dict[str, str] = {"raft.model.": "raft", "": "stereo"}

SAFETENSORS_SUFFIXES = (".safetensors",)

#: The key prefix of the RAFT weights; a trained checkpoint has none.
RAFT_PREFIX = next(prefix for prefix, part in CHECKPOINT_PARTS.items() if part == "raft")

TRAINED_FORMAT = "bidastereo-trained"
TRAINED_FORMAT_VERSION = "1"
#: The inference settings a trained checkpoint may recommend (``StereoVideoModel.predict``'s options).
RECOMMENDED_KEYS = ("iters", "window", "overlap", "carry_state", "schedule")


@dataclass(frozen=True)
class TrainedMetadata:
    """The header of a ``bidastereo-trained`` checkpoint (see the module docstring)."""

    config: BiDAStereoConfig  # the architecture of the stored network
    flow: str  # the flow backend it was trained with
    recommended: dict[str, object]  # inference settings, keys among RECOMMENDED_KEYS
    metadata: dict[str, object]  # free-form: recipe, steps, data, measured quality


def network_sha256(network: nn.Module) -> str:
    """SHA-256 of what a network computes: its config (``network.config.to_dict()``, where it has
    one) and every weight's name, shape, dtype and bytes, in name order. It names a base model in an
    adaptation's card and an exported graph in the ONNX cache."""
    digest = hashlib.sha256()
    config = getattr(network, "config", None)
    if config is not None:
        digest.update(json.dumps(config.to_dict(), sort_keys=True).encode())
    for name, value in sorted(network.state_dict().items()):
        tensor = value.detach().to("cpu").contiguous()
        digest.update(f"{name}:{tuple(tensor.shape)}:{tensor.dtype}".encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def read_checkpoint(path: str | os.PathLike[str]) -> dict[str, Tensor]:
    """Load a ``.safetensors`` or PyTorch (``.pth``/``.pt``) checkpoint as a flat state dict.

    Accepts the state dict itself or ``{"model": state_dict}``, with or without ``module.``
    prefixes. Pickles are read with ``weights_only=True``: no pickled code is executed.
    """
    return _read(Path(path))[0]


def read_checkpoint_with_metadata(path: str | os.PathLike[str]) -> tuple[dict[str, Tensor], TrainedMetadata | None]:
    """:func:`read_checkpoint` and :func:`read_trained_metadata` of one file, read once."""
    path = Path(path)
    state, header = _read(path)
    return state, _trained_metadata(header, path)


def read_trained_metadata(path: str | os.PathLike[str]) -> TrainedMetadata | None:
    """The metadata of a checkpoint saved by :func:`save_trained_weights`; ``None`` for any other.

    Reads the safetensors header only, not the tensors. Other checkpoints (the authors' ``.pth``
    files, plain or converted ``.safetensors``) give ``None``. A file of this format whose
    metadata is corrupt, or of an unknown ``format_version``, raises one :class:`CheckpointError`
    naming the file and the field.
    """
    path = Path(path)
    _check_is_file(path)
    if not _is_safetensors(path):
        return None
    try:
        with safe_open(str(path), framework="pt") as file:
            header = file.metadata()
    except (SafetensorError, OSError, ValueError) as error:
        raise CheckpointError(f"{str(path)!r} is not a readable safetensors file: {error}") from None
    return _trained_metadata(header, path)


def _check_is_file(path: Path) -> None:
    if not path.is_file():
        raise CheckpointError(f"checkpoint {str(path)!r} does not exist or is not a file")


def _is_safetensors(path: Path) -> bool:
    return path.suffix.lower() in SAFETENSORS_SUFFIXES or _looks_like_safetensors(path)


def _read(path: Path) -> tuple[dict[str, Tensor], dict[str, str] | None]:
    """The flat state dict of a checkpoint, and its safetensors header metadata (``None`` for pickles)."""
    _check_is_file(path)
    header: dict[str, str] | None = None
    if _is_safetensors(path):
        try:
            with safe_open(str(path), framework="pt") as file:
                header = file.metadata()
                state = {key: file.get_tensor(key) for key in file.keys()}
        except (SafetensorError, OSError, ValueError) as error:
            raise CheckpointError(f"{str(path)!r} is not a readable safetensors file: {error}") from None
    else:
        try:
            with warnings.catch_warnings():  # torch's advice to use weights_only=False is not ours
                warnings.simplefilter("ignore")
                state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as error:  # the weights-only unpickler raises almost anything on bad bytes
            kind = "holds objects other than tensors" if isinstance(error, pickle.UnpicklingError) else "is corrupt"
            raise CheckpointError(
                f"{str(path)!r} is not a PyTorch checkpoint that can be loaded safely: it {kind} "
                f"({type(error).__name__}); only state dicts of tensors are accepted"
            ) from None
    return _as_state_dict(state, path), header


def _trained_metadata(header: Mapping[str, str] | None, path: Path) -> TrainedMetadata | None:
    """Parse a safetensors header of the ``bidastereo-trained`` format; ``None`` for other files."""
    if not header or header.get("format") != TRAINED_FORMAT:
        return None

    def field(name: str) -> str:
        if name not in header:
            raise CheckpointError(f"{str(path)!r} is a {TRAINED_FORMAT} checkpoint without its {name!r} metadata field")
        return header[name]

    def bad(name: str, problem: str) -> CheckpointError:
        return CheckpointError(f"{str(path)!r}: the {name!r} metadata field {problem}")

    def json_object(name: str) -> dict[str, object]:
        try:
            value = json.loads(field(name))
        except json.JSONDecodeError as error:
            raise bad(name, f"is not valid JSON ({error})") from None
        if not isinstance(value, dict):
            raise bad(name, f"must be a JSON object, got {type(value).__name__}")
        return value

    version = field("format_version")
    if version != TRAINED_FORMAT_VERSION:
        raise bad(
            "format_version",
            f"is {version!r}, but this version of bidastereo reads {TRAINED_FORMAT} version "
            f"{TRAINED_FORMAT_VERSION!r} only; upgrade bidastereo",
        )
    try:
        config = BiDAStereoConfig.from_dict(json_object("config"))
    except ValueError as error:
        if isinstance(error, CheckpointError):
            raise
        raise bad("config", f"does not describe a BiDAStereoConfig: {error}") from None
    flow = field("flow")
    if not flow:
        raise bad("flow", "is empty; it must name the flow backend the network was trained with")
    recommended = json_object("recommended")
    problems = recommended_problems(recommended)
    if problems:
        raise bad("recommended", "is invalid: " + "; ".join(problems))
    return TrainedMetadata(config, flow, recommended, json_object("metadata"))


def recommended_problems(recommended: Mapping[str, object]) -> list[str]:
    """The problems of a mapping of recommended inference settings (empty: valid): every unknown
    key, and the first bad value.

    Keys must be among :data:`RECOMMENDED_KEYS`; the values, with the library's defaults for
    those left out, must pass :func:`bidastereo.settings.check_settings`, the check of a call's
    own settings.
    """
    if not isinstance(recommended, Mapping):
        return [f"recommended settings must be a mapping, got {type(recommended).__name__}"]
    allowed = ", ".join(RECOMMENDED_KEYS)
    problems = [f"unknown key {key!r} (allowed: {allowed})" for key in recommended if key not in RECOMMENDED_KEYS]
    settings = {**DEFAULT_SETTINGS, **{key: value for key, value in recommended.items() if key in RECOMMENDED_KEYS}}
    try:
        check_settings(**settings)
    except InputError as error:
        problems.append(str(error))
    return problems


def _looks_like_safetensors(path: Path) -> bool:
    """A safetensors file starts with an 8-byte header length and then ``{``, whatever its name."""
    with open(path, "rb") as file:
        head = file.read(9)
    return len(head) == 9 and head[8:9] == b"{" and int.from_bytes(head[:8], "little") < path.stat().st_size


def _as_state_dict(state: object, path: Path) -> dict[str, Tensor]:
    if isinstance(state, Mapping) and "model" in state and isinstance(state["model"], Mapping):
        state = state["model"]
    if not isinstance(state, Mapping):
        raise CheckpointError(
            f"{str(path)!r} holds a {type(state).__name__}, not a state dict (a mapping of parameter names to tensors)"
        )
    if not state:
        raise CheckpointError(f"{str(path)!r} holds an empty state dict")
    not_tensors = [str(key) for key, value in state.items() if not isinstance(value, Tensor)]
    if not_tensors:
        raise CheckpointError(
            f"{str(path)!r} is not a state dict: {len(not_tensors)} entries are not tensors, e.g. {not_tensors[:3]}"
        )
    flat: dict[str, Tensor] = {}
    for key, value in state.items():
        name = str(key).removeprefix("module.")
        if name in flat:
            raise CheckpointError(f"{str(path)!r} holds {name!r} twice (with and without the 'module.' prefix)")
        flat[name] = value
    return flat


def split_checkpoint(state: Mapping[str, Tensor]) -> dict[str, dict[str, Tensor]]:
    """Distribute checkpoint keys over the model's parts with :data:`CHECKPOINT_PARTS`."""
    parts: dict[str, dict[str, Tensor]] = {part: {} for part in CHECKPOINT_PARTS.values()}
    for key, value in state.items():
        prefix = next(p for p in CHECKPOINT_PARTS if key.startswith(p))
        parts[CHECKPOINT_PARTS[prefix]][key[len(prefix) :]] = value
    return parts


def join_checkpoint(parts: Mapping[str, Mapping[str, Tensor]]) -> dict[str, Tensor]:
    """The inverse of :func:`split_checkpoint`: part state dicts -> one checkpoint."""
    prefix_of = {part: prefix for prefix, part in CHECKPOINT_PARTS.items()}
    return {prefix_of[part] + key: value for part, state in parts.items() for key, value in state.items()}


def checkpoint_problems(state: Mapping[str, Tensor], expected: Mapping[str, Tensor]) -> list[str]:
    """Every difference between a checkpoint and the keys and shapes a model expects."""
    problems = []
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing:
        problems.append(f"{len(missing)} missing keys: {_listing(missing)}")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected keys: {_listing(unexpected)}")
    for key in sorted(set(state) & set(expected)):
        have, want = state[key], expected[key]
        if tuple(have.shape) != tuple(want.shape):
            problems.append(f"{key}: shape {tuple(have.shape)}, expected {tuple(want.shape)}")
        elif have.dtype.is_floating_point != want.dtype.is_floating_point:
            problems.append(f"{key}: dtype {have.dtype}, expected {want.dtype}")
    return problems


def _listing(keys: list[str], limit: int = 8) -> str:
    shown = ", ".join(keys[:limit])
    return shown + (f", ... ({len(keys) - limit} more)" if len(keys) > limit else "")


def load_into(modules: Mapping[str, nn.Module], state: Mapping[str, Tensor], source: str = "checkpoint") -> None:
    """Check ``state`` against the parts' modules and load it strictly, casting to their dtypes.

    Raises one :class:`CheckpointError` listing every missing key, unexpected key and wrong shape.
    """
    expected = join_checkpoint({part: module.state_dict() for part, module in modules.items()})
    problems = checkpoint_problems(state, expected)
    problems += [
        f"{key}: holds NaN or infinite values"
        for key, value in sorted(state.items())
        if value.dtype.is_floating_point and not bool(torch.isfinite(value).all())
    ]
    if problems:
        raise CheckpointError(f"{source} does not match the BiDAStereo network:\n  - " + "\n  - ".join(problems))
    cast = {key: value.to(expected[key].dtype) for key, value in state.items()}  # e.g. fp16 files
    for part, part_state in split_checkpoint(cast).items():
        if part in modules:  # a part not given (no RAFT) has no keys here: they were unexpected
            modules[part].load_state_dict(part_state, strict=True)
    # Keys naming one module (aliases such as norm3 / downsample.1) must have agreed.
    loaded = join_checkpoint({part: module.state_dict() for part, module in modules.items()})
    disagreeing = sorted(key for key, value in cast.items() if not torch.equal(loaded[key], value))
    if disagreeing:
        raise CheckpointError(
            f"{source} gives different values to keys that name the same module: {_listing(disagreeing)}"
        )


def save_checkpoint(state: Mapping[str, Tensor], path: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
    """Write a state dict as ``.safetensors`` atomically (aliased tensors are stored as copies)."""
    path = Path(path)
    if path.suffix.lower() not in SAFETENSORS_SUFFIXES:
        raise CheckpointError(f"cannot save {str(path)!r}: checkpoints are written as .safetensors")
    tensors = {key: value.detach().to("cpu").contiguous().clone() for key, value in state.items()}
    data = save(tensors, metadata={"format": "pt", "source": "bidastereo"})
    return write_bytes_atomically(path, data, overwrite=overwrite)


def save_trained_weights(
    path: str | os.PathLike[str],
    network: BiDAStereoNet,
    *,
    flow: str,
    recommended: Mapping[str, object],
    metadata: Mapping[str, object] | None = None,
    dtype: torch.dtype = torch.float16,
    overwrite: bool = False,
) -> Path:
    """Save a stereo network trained by this library as a ``bidastereo-trained`` ``.safetensors`` file.

    Stores ``network``'s state dict in the authors' key layout (the stereo part only: no RAFT),
    floating-point tensors cast to ``dtype`` (others as they are), and the header metadata
    described in this module's docstring. ``flow`` names the flow backend the network was trained
    with (it becomes the loaded model's default); ``recommended`` holds inference settings (keys
    among :data:`RECOMMENDED_KEYS`) that ``predict``/``stream`` use when the caller gives none;
    ``metadata`` is anything JSON-serialisable (recipe, steps, data, measured quality).
    The file is written atomically; an existing one is refused unless ``overwrite``.
    Load it with ``StereoVideoModel.from_pretrained(path)``.
    """
    from .network import BiDAStereoNet

    path = Path(path)
    if path.suffix.lower() not in SAFETENSORS_SUFFIXES:
        raise CheckpointError(f"cannot save {str(path)!r}: trained checkpoints are written as .safetensors")
    if not isinstance(network, BiDAStereoNet):
        raise InputError(f"network must be a BiDAStereoNet (the stereo network), got {type(network).__name__}")
    if not isinstance(flow, str) or not flow:
        raise InputError(f"flow must name the flow backend the network was trained with, got {flow!r}")
    if flow == "raft":
        raise InputError(
            "flow='raft' cannot be a trained checkpoint's default: the file holds the stereo network only, "
            "without RAFT weights; train and save with a weight-free backend such as 'dis'"
        )
    if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
        raise InputError(f"dtype must be a floating-point torch.dtype, got {dtype!r}")
    problems = recommended_problems(recommended)
    if problems:
        raise InputError("invalid recommended settings: " + "; ".join(problems))
    if metadata is not None and not isinstance(metadata, Mapping):
        raise InputError(f"metadata must be a mapping (a JSON object), got {type(metadata).__name__}")
    header = {
        "format": TRAINED_FORMAT,
        "format_version": TRAINED_FORMAT_VERSION,
        "config": json.dumps(network.config.to_dict(), sort_keys=True),
        "flow": flow,
        "recommended": _json(dict(recommended), "recommended"),
        "metadata": _json(dict(metadata or {}), "metadata"),
    }
    check_output_path(path, overwrite=overwrite)  # before the copy of every tensor
    tensors = {
        key: (value.to(dtype) if value.is_floating_point() else value).detach().to("cpu").contiguous().clone()
        for key, value in join_checkpoint({"stereo": network.state_dict()}).items()
    }
    overflowing = sorted(
        key for key, value in tensors.items() if value.is_floating_point() and not bool(torch.isfinite(value).all())
    )
    if overflowing:
        raise InputError(
            f"cannot save the network as {dtype}: {len(overflowing)} tensors hold NaN or infinite values "
            f"(or values beyond the range of {dtype}): {_listing(overflowing)}"
        )
    return write_bytes_atomically(path, _canonical_header(save(tensors, metadata=header)), overwrite=overwrite)


def _canonical_header(data: bytes) -> bytes:
    """The same ``.safetensors`` bytes with the header's keys sorted: safetensors writes the
    metadata in a hash map's order, which changes from call to call, so that the same network
    and metadata would otherwise not give the same file."""
    (size,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + size])
    text = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)  # the format pads the header with spaces to 8 bytes
    return struct.pack("<Q", len(text)) + text + data[8 + size :]


def _json(value: object, name: str) -> str:
    try:
        return json.dumps(value, sort_keys=True, allow_nan=False)
    except (TypeError, ValueError) as error:
        raise InputError(
            f"{name} must be JSON-serialisable (dicts with string keys, lists, strings, finite numbers, "
            f"booleans, None): {error}"
        ) from None


def check_checkpoint(state: Mapping[str, Tensor], source: str, config=None) -> None:
    """Raise :class:`CheckpointError` unless ``state`` loads into the networks of ``config``."""
    from .config import BiDAStereoConfig
    from .network import RAFT, BiDAStereoNet

    config = config or BiDAStereoConfig()
    load_into({"raft": RAFT(config.raft), "stereo": BiDAStereoNet(config)}, state, source)


def convert_checkpoint(source: str | os.PathLike[str], destination: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
    """Check a ``.pth``/``.pt``/``.safetensors`` checkpoint against the network and save it as ``.safetensors``.

    The output keeps the authors' key layout (aliased keys included), so it loads anywhere the
    original does, without pickle.
    """
    destination = Path(destination)
    if destination.suffix.lower() not in SAFETENSORS_SUFFIXES:
        raise CheckpointError(f"cannot convert to {str(destination)!r}: the output must end in .safetensors")
    check_output_path(destination, overwrite=overwrite)  # before the (slow) read and check
    state = read_checkpoint(source)
    check_checkpoint(state, f"checkpoint {str(source)!r}")
    return save_checkpoint(state, destination, overwrite=overwrite)

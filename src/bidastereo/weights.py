"""Reading, checking and converting checkpoints in the authors' key layout (spec section 8).

A checkpoint is one state dict with keys ``raft.model.*`` (the RAFT flow network) and the
stereo network's ``fnet.*`` / ``update_block.*``. :data:`CHECKPOINT_PARTS` is the one mapping
table between that layout and this library's modules; every other key name is the module
tree's own, and loading is strict.
"""

from __future__ import annotations

import os
import pickle
import warnings
from collections.abc import Mapping
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save
from torch import Tensor, nn

from .errors import CheckpointError
from .io.atomic import check_output_path, write_bytes_atomically

#: Checkpoint key prefix -> the part of the model it belongs to (the rest of the key is the
#: part's own ``state_dict`` key). The empty prefix takes every key no other prefix claims.
CHECKPOINT_PARTS: dict[str, str] = {"raft.model.": "raft", "": "stereo"}

SAFETENSORS_SUFFIXES = (".safetensors",)


def read_checkpoint(path: str | os.PathLike[str]) -> dict[str, Tensor]:
    """Load a ``.safetensors`` or PyTorch (``.pth``/``.pt``) checkpoint as a flat state dict.

    Accepts the state dict itself or ``{"model": state_dict}``, with or without ``module.``
    prefixes. Pickles are read with ``weights_only=True``: no pickled code is executed.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {str(path)!r} does not exist or is not a file")
    if path.suffix.lower() in SAFETENSORS_SUFFIXES or _looks_like_safetensors(path):
        try:
            state = load_file(str(path))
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
    return _as_state_dict(state, path)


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
    cast = {key: value.to(expected[key].dtype) for key, value in state.items()}
    for part, part_state in split_checkpoint(cast).items():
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

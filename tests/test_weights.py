"""Tests of checkpoint reading, checking, loading and conversion (spec section 8).

The module tree must reproduce the authors' key layout exactly (``state_dict_schema.json``);
every accepted file shape (``.safetensors``, ``.pth``/``.pt``, ``{"model": ...}``, ``module.``
prefixes) must load to bit-identical weights; every bad file must be refused with a
``CheckpointError`` that says what is wrong, without executing pickled code.

"""

from __future__ import annotations

import json
import math
import os
import random
import re
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file
from torch import Tensor

from bidastereo import StereoVideoModel
from bidastereo.errors import BiDAStereoError, CheckpointError, OutputExistsError
from bidastereo.network import RAFT, BiDAStereoNet
from bidastereo.weights import (
    CHECKPOINT_PARTS,
    checkpoint_problems,
    convert_checkpoint,
    join_checkpoint,
    read_checkpoint,
    save_checkpoint,
    split_checkpoint,
)

NUM_KEYS = 260
NUM_VALUES = 12_165_345  # every state dict entry, buffers and both names of an alias included
NUM_RAFT_PARAMETERS = 5_257_536  # RAFT's distinct learnable parameters (spec section 8)
REGISTERED = ("bidastereo-sf", "bidastereo-sf-dr")
ALIASED_PAIRS = [
    (f"raft.model.cnet.layer{layer}.0.norm3.{name}", f"raft.model.cnet.layer{layer}.0.downsample.1.{name}")
    for layer in (2, 3)
    for name in ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")
]
# One key from each part of the network, and one of an aliased pair.
SAMPLE_KEYS = [
    "raft.model.fnet.conv1.weight",
    "raft.model.cnet.layer2.0.norm3.running_var",
    "fnet.layer3.1.conv2.bias",
    "update_block.mask.2.weight",
]


# --------------------------------------------------------------------------------- helpers
def fresh_parts() -> dict[str, torch.nn.Module]:
    return {"raft": RAFT(), "stereo": BiDAStereoNet()}


def fresh_state() -> dict[str, Tensor]:
    """The checkpoint layout of freshly built (randomly initialised) networks."""
    return join_checkpoint({part: module.state_dict() for part, module in fresh_parts().items()})


def model_state(model: StereoVideoModel) -> dict[str, Tensor]:
    """A loaded model's weights in the checkpoint layout (aliased keys share storage)."""
    return join_checkpoint({"raft": model.raft.state_dict(), "stereo": model.network.state_dict()})


def assert_same_tensors(actual: dict[str, Tensor], expected: dict[str, Tensor]) -> None:
    assert sorted(actual) == sorted(expected)
    different = [
        key
        for key in expected
        if actual[key].dtype != expected[key].dtype or not torch.equal(actual[key], expected[key])
    ]
    assert not different, f"{len(different)} tensors differ, e.g. {different[:5]}"


def problem_lines(error: pytest.ExceptionInfo[CheckpointError]) -> list[str]:
    """The ``- ...`` lines of a CheckpointError from ``load_into``."""
    return [line.strip()[2:] for line in str(error.value).splitlines() if line.strip().startswith("- ")]


class CreatesMarker:
    """Unpickling this runs ``exec``: it creates ``path``. weights_only=True must refuse it."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self):
        return (exec, (f"open({str(self.path)!r}, 'w').close()",))


# -------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def schema(reference_dir: Path) -> dict[str, dict]:
    return json.loads((reference_dir / "state_dict_schema.json").read_text())


@pytest.fixture(scope="module")
def reference_state(reference_weights: Path) -> dict[str, Tensor]:
    """The reference weights as float32 (exactly the fp16 values), one tensor per key."""
    return {
        key: value.float() if value.is_floating_point() else value
        for key, value in load_file(str(reference_weights)).items()
    }


@pytest.fixture(scope="module")
def reference_pth(tmp_path_factory: pytest.TempPathFactory, reference_model: StereoVideoModel) -> Path:
    """The reference weights as the authors' code saves them: ``torch.save(model.state_dict())``.

    Aliased keys share storage, as in a state dict taken from the module tree.
    """
    path = tmp_path_factory.mktemp("reference_pth") / "bidastereo.pth"
    torch.save(model_state(reference_model), path)
    return path


@pytest.fixture(scope="module")
def small_clip(golden_forward: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
    """One frame of the golden clip, cropped to 64 x 64 (padded to 128 x 128 inside): cheap."""
    return golden_forward["left"][:1, :, :64, :64], golden_forward["right"][:1, :, :64, :64]


@pytest.fixture(scope="module")
def reference_prediction(reference_model: StereoVideoModel, small_clip: tuple[Tensor, Tensor]) -> Tensor:
    return reference_model.predict(*small_clip, iters=2).disparity


# ------------------------------------------------------------------- 1. the module tree's layout
def test_module_tree_matches_the_official_schema(schema: dict[str, dict]) -> None:
    state = fresh_state()
    assert len(schema) == NUM_KEYS
    assert sorted(state) == sorted(schema)
    wrong = {
        key: (tuple(value.shape), str(value.dtype).removeprefix("torch."), schema[key])
        for key, value in state.items()
        if list(value.shape) != schema[key]["shape"] or str(value.dtype) != f"torch.{schema[key]['dtype']}"
    }
    assert not wrong
    assert sum(value.numel() for value in state.values()) == NUM_VALUES
    assert sum(math.prod(entry["shape"]) for entry in schema.values()) == NUM_VALUES


def test_raft_parameter_count() -> None:
    assert sum(parameter.numel() for parameter in RAFT().parameters()) == NUM_RAFT_PARAMETERS


def test_reference_weights_follow_the_schema(reference_weights: Path, schema: dict[str, dict]) -> None:
    stored = load_file(str(reference_weights))
    assert sorted(stored) == sorted(schema)
    assert all(list(stored[key].shape) == entry["shape"] for key, entry in schema.items())
    assert {str(value.dtype) for value in stored.values()} == {"torch.float16", "torch.int64"}
    assert checkpoint_problems(stored, fresh_state()) == []


@pytest.mark.parametrize("norm3, downsample", ALIASED_PAIRS, ids=lambda key: key.removeprefix("raft.model.cnet."))
def test_aliased_keys_name_one_module(norm3: str, downsample: str) -> None:
    raft = RAFT()
    layer = int(norm3.split(".")[3][-1])
    block = getattr(raft.cnet, f"layer{layer}")[0]
    assert block.norm3 is block.downsample[1]

    local = lambda key: key.removeprefix("raft.model.")  # noqa: E731
    before = raft.state_dict()[local(norm3)]
    new = torch.full_like(before, 7)
    raft.load_state_dict({local(downsample): new}, strict=False)  # load only one of the two names
    after = raft.state_dict()
    assert torch.equal(after[local(norm3)], new)
    assert torch.equal(after[local(downsample)], new)


def test_loaded_model_keeps_the_aliases_shared(reference_model: StereoVideoModel) -> None:
    state = model_state(reference_model)
    for norm3, downsample in ALIASED_PAIRS:
        assert state[norm3].data_ptr() == state[downsample].data_ptr()


# -------------------------------------------------------------- 2. the one mapping table
def test_checkpoint_parts_table() -> None:
    assert CHECKPOINT_PARTS == {"raft.model.": "raft", "": "stereo"}


def test_split_puts_every_key_in_exactly_one_part() -> None:
    parts = fresh_parts()
    state = join_checkpoint({part: module.state_dict() for part, module in parts.items()})
    split = split_checkpoint(state)
    assert set(split) == {"raft", "stereo"}
    assert sum(len(part_state) for part_state in split.values()) == len(state) == NUM_KEYS
    assert list(split["raft"]) == list(parts["raft"].state_dict())
    assert list(split["stereo"]) == list(parts["stereo"].state_dict())
    assert all(key.startswith(("fnet.", "update_block.")) for key in split["stereo"])
    assert [key for key in state if key.startswith("raft.model.")] == ["raft.model." + key for key in split["raft"]]


def test_split_join_round_trip() -> None:
    state = fresh_state()
    joined = join_checkpoint(split_checkpoint(state))
    assert list(joined) == list(state)
    assert all(joined[key] is state[key] for key in state)
    parts = split_checkpoint(state)
    assert split_checkpoint(join_checkpoint(parts)) == parts


# ------------------------------------------------------- 3. every accepted file shape
def _prefixed(state: dict[str, Tensor]) -> dict[str, Tensor]:
    return {"module." + key: value for key, value in state.items()}


CHECKPOINT_SHAPES: dict[str, tuple[str, Callable[[dict[str, Tensor]], object]]] = {
    "state_dict": ("bidastereo.pth", lambda state: state),
    "model_dict": ("bidastereo.pth", lambda state: {"model": state}),
    "module_prefix": ("bidastereo.pth", _prefixed),
    "model_dict_module_prefix": ("bidastereo.pth", lambda state: {"model": _prefixed(state)}),
    "training_checkpoint": ("bidastereo.pth", lambda state: {"model": state, "total_steps": 80000}),
    "pt_suffix": ("bidastereo.pt", lambda state: state),
}


@pytest.mark.parametrize("shape", CHECKPOINT_SHAPES)
def test_pickled_checkpoint_shapes_load_identically(
    shape: str, tmp_path: Path, reference_state: dict[str, Tensor], reference_model: StereoVideoModel
) -> None:
    filename, wrap = CHECKPOINT_SHAPES[shape]
    path = tmp_path / filename
    torch.save(wrap(reference_state), path)
    model = StereoVideoModel.from_pretrained(path, device="cpu")
    assert_same_tensors(model_state(model), model_state(reference_model))


def test_state_dict_with_shared_aliases_loads_identically(
    reference_pth: Path, reference_model: StereoVideoModel
) -> None:
    model = StereoVideoModel.from_pretrained(reference_pth, device="cpu")
    assert_same_tensors(model_state(model), model_state(reference_model))


def test_pickled_checkpoint_predicts_identically(
    tmp_path: Path,
    reference_state: dict[str, Tensor],
    small_clip: tuple[Tensor, Tensor],
    reference_prediction: Tensor,
) -> None:
    path = tmp_path / "bidastereo.pth"
    torch.save({"model": _prefixed(reference_state)}, path)
    model = StereoVideoModel.from_pretrained(path, device="cpu")
    disparity = model.predict(*small_clip, iters=2).disparity
    assert disparity.shape == (1, 64, 64)
    assert torch.isfinite(disparity).all()
    assert torch.equal(disparity, reference_prediction)


# ------------------------------------------------------------------------- 4. conversion
def test_convert_round_trip(tmp_path: Path, reference_pth: Path, reference_state: dict[str, Tensor]) -> None:
    destination = tmp_path / "bidastereo.safetensors"
    assert convert_checkpoint(reference_pth, destination) == destination
    assert [entry.name for entry in tmp_path.iterdir()] == [destination.name]  # no temporary left
    assert_same_tensors(read_checkpoint(destination), reference_state)
    assert_same_tensors(read_checkpoint(destination), read_checkpoint(reference_pth))


def test_convert_refuses_to_overwrite(tmp_path: Path, reference_pth: Path, reference_state: dict[str, Tensor]) -> None:
    destination = tmp_path / "bidastereo.safetensors"
    destination.write_bytes(b"original")
    with pytest.raises(OutputExistsError, match=re.escape(str(destination))):
        convert_checkpoint(reference_pth, destination)
    assert destination.read_bytes() == b"original"

    convert_checkpoint(reference_pth, destination, overwrite=True)
    assert_same_tensors(read_checkpoint(destination), reference_state)


@pytest.mark.parametrize("overwrite", [False, True], ids=["new", "overwrite"])
@pytest.mark.parametrize(
    "content",
    [b"\x00not a checkpoint", None],
    ids=["random_bytes", "wrong_keys"],
)
def test_converting_a_bad_checkpoint_writes_nothing(tmp_path: Path, content: bytes | None, overwrite: bool) -> None:
    source = tmp_path / "bad.pth"
    if content is None:
        torch.save({"fnet.conv1.weight": torch.zeros(3)}, source)
    else:
        source.write_bytes(content)
    destination = tmp_path / "out.safetensors"
    if overwrite:
        destination.write_bytes(b"original")
    with pytest.raises(CheckpointError, match=re.escape(str(source))):
        convert_checkpoint(source, destination, overwrite=overwrite)
    expected = {"bad.pth", "out.safetensors"} if overwrite else {"bad.pth"}
    assert {entry.name for entry in tmp_path.iterdir()} == expected
    if overwrite:
        assert destination.read_bytes() == b"original"


# -------------------------------------------------------- 5. each bad checkpoint, its message
def _missing(state: dict[str, Tensor], key: str) -> tuple[dict[str, Tensor], str]:
    del state[key]
    return state, rf"1 missing keys: {re.escape(key)}$"


def _unexpected(state: dict[str, Tensor], key: str) -> tuple[dict[str, Tensor], str]:
    extra = key + "_extra"
    state[extra] = torch.zeros(1)
    return state, rf"1 unexpected keys: {re.escape(extra)}$"


def _wrong_shape(state: dict[str, Tensor], key: str) -> tuple[dict[str, Tensor], str]:
    shape = tuple(state[key].shape)
    state[key] = torch.zeros(2, 3)
    return state, rf"{re.escape(key)}: shape \(2, 3\), expected {re.escape(str(shape))}$"


@pytest.mark.parametrize("key", SAMPLE_KEYS)
@pytest.mark.parametrize("damage", [_missing, _unexpected, _wrong_shape], ids=["missing", "unexpected", "wrong_shape"])
def test_key_problem_is_rejected_with_its_own_message(
    damage: Callable, key: str, reference_state: dict[str, Tensor]
) -> None:
    state, pattern = damage(dict(reference_state), key)
    with pytest.raises(CheckpointError, match="does not match the BiDAStereo network") as error:
        StereoVideoModel.from_state_dict(state, device="cpu", source="test checkpoint")
    assert str(error.value).startswith("test checkpoint ")
    lines = problem_lines(error)
    assert len(lines) == 1
    assert re.search(pattern, lines[0])


def test_all_problems_are_listed_in_one_error(tmp_path: Path, reference_state: dict[str, Tensor]) -> None:
    state = dict(reference_state)
    del state["fnet.conv1.weight"]
    state["fnet.conv9.weight"] = torch.zeros(1)
    state["update_block.mask.2.weight"] = torch.zeros(5)
    state["raft.model.fnet.conv2.bias"] = torch.zeros(256, dtype=torch.int64)
    path = tmp_path / "bad.safetensors"
    save_file(state, str(path))
    with pytest.raises(CheckpointError, match=re.escape(str(path))) as error:
        StereoVideoModel.from_pretrained(path, device="cpu")
    assert problem_lines(error) == [
        "1 missing keys: fnet.conv1.weight",
        "1 unexpected keys: fnet.conv9.weight",
        "raft.model.fnet.conv2.bias: dtype torch.int64, expected torch.float32",
        f"update_block.mask.2.weight: shape (5,), expected {tuple(reference_state['update_block.mask.2.weight'].shape)}",
    ]


def test_long_key_lists_are_abbreviated() -> None:
    with pytest.raises(CheckpointError) as error:
        StereoVideoModel.from_state_dict({"weight": torch.zeros(1)}, device="cpu")
    missing, unexpected = problem_lines(error)
    assert missing.startswith(f"{NUM_KEYS} missing keys: ")
    assert missing.endswith(f", ... ({NUM_KEYS - 8} more)")
    assert unexpected == "1 unexpected keys: weight"


def _random_bytes(size: int = 4096, seed: int = 0) -> bytes:
    return random.Random(seed).randbytes(size)


NOT_SAFE_PYTORCH = "is not a PyTorch checkpoint that can be loaded safely"
NOT_SAFETENSORS = "is not a readable safetensors file"
NOT_A_STATE_DICT = "not a state dict"

UNREADABLE_FILES: dict[str, tuple[str, Callable[[Path], None], str]] = {
    "random_bytes_pth": ("x.pth", lambda path: path.write_bytes(_random_bytes()), NOT_SAFE_PYTORCH),
    "random_bytes_safetensors": ("x.safetensors", lambda path: path.write_bytes(_random_bytes()), NOT_SAFETENSORS),
    "empty_pth": ("x.pth", lambda path: path.write_bytes(b""), NOT_SAFE_PYTORCH),
    "empty_safetensors": ("x.safetensors", lambda path: path.write_bytes(b""), NOT_SAFETENSORS),
    "truncated_pth": (
        "x.pth",
        lambda path: (torch.save({"a": torch.zeros(1000)}, path), path.write_bytes(path.read_bytes()[:300])),
        NOT_SAFE_PYTORCH,
    ),
    "list": ("x.pth", lambda path: torch.save([1, 2, 3], path), "holds a list, " + NOT_A_STATE_DICT),
    "tensor": ("x.pth", lambda path: torch.save(torch.zeros(3), path), "holds a Tensor, " + NOT_A_STATE_DICT),
    "non_tensor_values": (
        "x.pth",
        lambda path: torch.save({"a": 1}, path),
        re.escape("is not a state dict: 1 entries are not tensors, e.g. ['a']"),
    ),
    "empty_dict": ("x.pth", lambda path: torch.save({}, path), "holds an empty state dict"),
    "empty_model_dict": ("x.pth", lambda path: torch.save({"model": {}}, path), "holds an empty state dict"),
    "empty_safetensors_dict": ("x.safetensors", lambda path: save_file({}, str(path)), "holds an empty state dict"),
}


@pytest.mark.parametrize("kind", UNREADABLE_FILES)
def test_unreadable_file_is_rejected(kind: str, tmp_path: Path) -> None:
    filename, write, pattern = UNREADABLE_FILES[kind]
    path = tmp_path / filename
    write(path)
    with pytest.raises(CheckpointError, match=pattern) as error:
        read_checkpoint(path)
    assert str(path) in str(error.value)
    with pytest.raises(CheckpointError, match=pattern):
        StereoVideoModel.from_pretrained(path, device="cpu")


@pytest.mark.parametrize(
    "data",
    [
        pytest.param(b"h\x05", id="memo_lookup"),
        pytest.param(b"J\x00", id="short_int"),
        pytest.param(b"\x80", id="short_proto"),
        pytest.param(b"garbage", id="bad_opcode"),
        pytest.param(b"(t.", id="not_a_torch_pickle"),
    ],
)
def test_malformed_pickle_is_a_checkpoint_error(data: bytes, tmp_path: Path) -> None:
    """Any bytes at all under a .pth name give a CheckpointError, never a raw unpickler error."""
    path = tmp_path / "x.pth"
    path.write_bytes(data)
    with pytest.raises(CheckpointError, match=NOT_SAFE_PYTORCH):
        read_checkpoint(path)


@pytest.mark.parametrize("nesting", ["top_level", "state_dict_value", "model_value"])
def test_pickled_code_is_never_executed(nesting: str, tmp_path: Path) -> None:
    marker = tmp_path / "marker"
    payload = CreatesMarker(marker)
    obj = {
        "top_level": payload,
        "state_dict_value": {"fnet.conv1.weight": payload},
        "model_value": {"model": {"fnet.conv1.weight": payload}},
    }[nesting]
    path = tmp_path / "evil.pth"
    torch.save(obj, path)
    with pytest.raises(CheckpointError, match=NOT_SAFE_PYTORCH):
        read_checkpoint(path)
    with pytest.raises(CheckpointError, match=NOT_SAFE_PYTORCH):
        StereoVideoModel.from_pretrained(path, device="cpu")
    assert not marker.exists()

    torch.load(path, weights_only=False)  # the payload is live: an unsafe load would run it
    assert marker.exists()


@pytest.mark.parametrize("kind", ["nonexistent", "directory"])
def test_missing_file_or_directory_is_rejected(kind: str, tmp_path: Path) -> None:
    path = tmp_path / "weights.pth"
    if kind == "directory":
        path.mkdir()
    with pytest.raises(CheckpointError, match=re.escape(f"{str(path)!r} does not exist or is not a file")):
        read_checkpoint(path)
    with pytest.raises(CheckpointError, match=re.escape(str(path))):
        StereoVideoModel.from_pretrained(path, device="cpu")


# ------------------------------------------------------------------------------ 6. dtypes
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32, torch.float64], ids=str)
def test_float_weights_of_any_precision_load_as_float32(dtype: torch.dtype, reference_state: dict[str, Tensor]) -> None:
    state = {key: value.to(dtype) if value.is_floating_point() else value for key, value in reference_state.items()}
    loaded = model_state(StereoVideoModel.from_state_dict(state, device="cpu"))
    expected = {key: value.float() if value.is_floating_point() else value for key, value in state.items()}
    assert_same_tensors(loaded, expected)


def test_fp16_reference_file_loads_as_float32(
    reference_model: StereoVideoModel, reference_state: dict[str, Tensor]
) -> None:
    assert_same_tensors(model_state(reference_model), reference_state)
    assert {parameter.dtype for parameter in reference_model.network.parameters()} == {torch.float32}
    assert {parameter.dtype for parameter in reference_model.raft.parameters()} == {torch.float32}


@pytest.mark.parametrize("dtype", [torch.int64, torch.int32, torch.bool], ids=str)
def test_integer_tensor_for_a_float_parameter_is_rejected(
    dtype: torch.dtype, reference_state: dict[str, Tensor]
) -> None:
    key = "update_block.mask.2.weight"
    state = dict(reference_state)
    state[key] = torch.ones_like(state[key], dtype=dtype)
    with pytest.raises(CheckpointError) as error:
        StereoVideoModel.from_state_dict(state, device="cpu")
    assert problem_lines(error) == [f"{key}: dtype {dtype}, expected torch.float32"]


# ----------------------------------------------------------------------- 7. unknown names
@pytest.mark.parametrize("name", ["bidastereo-kitti", "bidastereo_sf.pth", "BIDASTEREO-SF"])
def test_unknown_name_lists_the_registered_names(name: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # no file of that name can exist
    with pytest.raises(CheckpointError, match=re.escape(name)) as error:
        StereoVideoModel.from_pretrained(name, device="cpu")
    message = str(error.value)
    assert "neither an existing file nor a registered checkpoint name" in message
    assert all(registered in message for registered in REGISTERED)


# --------------------------------------------------------------- edge cases found in review
def test_keys_colliding_after_prefix_removal_are_rejected(tmp_path: Path) -> None:
    path = tmp_path / "x.pth"
    torch.save({"module.fnet.conv1.bias": torch.ones(64), "fnet.conv1.bias": torch.zeros(64)}, path)
    with pytest.raises(CheckpointError, match="fnet.conv1.bias"):
        read_checkpoint(path)


def test_aliased_keys_with_different_values_are_rejected(reference_state: dict[str, Tensor]) -> None:
    norm3, downsample = ALIASED_PAIRS[0]
    state = dict(reference_state)
    state[downsample] = state[norm3] + 1
    with pytest.raises(CheckpointError, match=re.escape(norm3)):
        StereoVideoModel.from_state_dict(state, device="cpu")


def test_saved_checkpoint_has_the_umask_mode(tmp_path: Path) -> None:
    umask = os.umask(0o022)
    os.umask(umask)
    path = tmp_path / "x.safetensors"
    save_checkpoint({"a": torch.zeros(2)}, path)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask


def test_convert_into_a_missing_folder_is_a_library_error(tmp_path: Path, reference_pth: Path) -> None:
    with pytest.raises(BiDAStereoError, match="does not exist"):
        convert_checkpoint(reference_pth, tmp_path / "missing" / "out.safetensors")


def test_converting_to_another_format_is_refused_before_the_source_is_read(tmp_path: Path) -> None:
    """The output is always .safetensors (readable without pickle); another name is refused
    first, before the (slow) read: the source here does not even exist."""
    destination = tmp_path / "out.pth"
    message = f"cannot convert to {str(destination)!r}: the output must end in .safetensors"
    with pytest.raises(CheckpointError, match=f"^{re.escape(message)}$"):
        convert_checkpoint(tmp_path / "never-read.pth", destination)
    assert not destination.exists()


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_weights_are_rejected_by_name(reference_state: dict[str, Tensor], bad: float) -> None:
    state = dict(reference_state)
    state["fnet.conv1.bias"] = state["fnet.conv1.bias"].clone()
    state["fnet.conv1.bias"][3] = bad
    with pytest.raises(CheckpointError, match="fnet.conv1.bias: holds NaN or infinite values"):
        StereoVideoModel.from_state_dict(state, device="cpu")


def test_a_safetensors_file_is_recognised_whatever_its_name(tmp_path: Path) -> None:
    path = tmp_path / "x.pth"
    save_file({"a": torch.arange(3.0)}, str(path))
    assert torch.equal(read_checkpoint(path)["a"], torch.arange(3.0))


def test_network_sha256_names_what_a_network_computes():
    """The same weights and config give the same digest (a copy too); any weight or the config changes it."""
    import copy

    from model_helpers import tiny_model

    from bidastereo.weights import network_sha256

    network = tiny_model().network
    digest = network_sha256(network)
    assert len(digest) == 64 and digest == network_sha256(copy.deepcopy(network))
    changed = copy.deepcopy(network)
    with torch.no_grad():
        next(changed.parameters()).view(-1)[0] += 1e-3
    assert network_sha256(changed) != digest
    other_config = copy.deepcopy(network)
    other_config.config = other_config.config.with_refinement()  # the same weights, another function
    assert network_sha256(other_config) != digest

"""Checkpoints trained by this library: the ``bidastereo-trained`` format, loading, recommended
settings, and the packaged ``bidastereo-compact`` entry of the hub.

Every file is made here from a randomly initialised compact network (``save_trained_weights``);
the real packaged weights are not needed (the package folder is monkeypatched where a test needs
the packaged name). Predictions use a 2-frame 64x64 clip and DIS flow: cheap on a CPU.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import urllib.request
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from model_helpers import random_clip, tiny_config

from bidastereo import BiDAStereoConfig, StereoVideoModel, hub
from bidastereo.apps import cli
from bidastereo import model as model_module
from bidastereo.errors import CheckpointError, InputError, OutputExistsError
from bidastereo.io import write_rgb_png
from bidastereo.model import resolve_settings
from bidastereo.network import RAFT, BiDAStereoNet
from bidastereo.weights import (
    RECOMMENDED_KEYS,
    TrainedMetadata,
    join_checkpoint,
    read_trained_metadata,
    save_checkpoint,
    save_trained_weights,
)

RECOMMENDED = {"iters": 4, "window": 10, "overlap": 2, "carry_state": False, "schedule": "stream"}
METADATA = {"recipe": "synthetic video, DIS flow", "steps": 3, "quality": {"epe": 1.25}}
EXPLICIT = {"iters": 2, "window": 2, "overlap": 1, "carry_state": True, "schedule": "stream"}  # no recommendation used
DEFAULTS = {"iters": 20, "window": 20, "overlap": None, "carry_state": False, "schedule": "stream"}
HEADER_KEYS = {"format", "format_version", "config", "flow", "recommended", "metadata"}
UNROUTABLE = "http://192.0.2.1:9"  # TEST-NET-1: never answers


# --------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def network() -> BiDAStereoNet:
    torch.manual_seed(0)
    return BiDAStereoNet(BiDAStereoConfig.compact()).eval()


@pytest.fixture(scope="module")
def trained_file(network: BiDAStereoNet, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("trained") / "compact.safetensors"
    assert save_trained_weights(path, network, flow="dis", recommended=RECOMMENDED, metadata=METADATA) == path
    return path


@pytest.fixture(scope="module")
def loaded(trained_file: Path) -> StereoVideoModel:
    return StereoVideoModel.from_pretrained(trained_file, device="cpu")


@pytest.fixture(scope="module")
def clip() -> tuple[torch.Tensor, torch.Tensor]:
    return random_clip(2, 64, 64)


@pytest.fixture
def packaged(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    """An empty folder standing in for the package's ``pretrained/`` folder; no network, no cache."""
    folder = tmp_path / "pretrained"
    folder.mkdir()
    monkeypatch.setattr(hub, "packaged_root", lambda: folder)
    monkeypatch.setenv(hub.URL_ENV, UNROUTABLE)
    monkeypatch.setenv(hub.CACHE_ENV, str(tmp_path / "cache"))

    def no_network(*arguments: object, **options: object) -> None:
        raise AssertionError("the network was used")

    monkeypatch.setattr(urllib.request, "urlopen", no_network)
    return folder


def write_folders(root: Path) -> tuple[Path, Path]:
    """The 2-frame 64x64 clip as ``root/left/img<t>.png`` and ``root/right/img<t>.png``."""
    folders = root / "left", root / "right"
    for folder, video in zip(folders, random_clip(2, 64, 64)):
        folder.mkdir()
        for index, frame in enumerate(video):
            write_rgb_png(folder / f"img{index}.png", frame.permute(1, 2, 0).numpy())
    return folders


def header(path: Path) -> dict[str, str]:
    with safe_open(str(path), framework="pt") as file:
        return file.metadata()


def rewrite(source: Path, destination: Path, **fields: str | None) -> Path:
    """A copy of ``source`` with header fields replaced (``None``: removed)."""
    metadata = header(source)
    for name, value in fields.items():
        if value is None:
            metadata.pop(name)
        else:
            metadata[name] = value
    save_file(load_file(str(source)), str(destination), metadata=metadata)
    return destination


# --------------------------------------------------------------------------------- the file format
def test_the_file_holds_the_stereo_network_in_fp16_and_the_metadata(trained_file: Path, network: BiDAStereoNet):
    metadata = header(trained_file)
    assert set(metadata) == HEADER_KEYS
    assert metadata["format"] == "bidastereo-trained" and metadata["format_version"] == "1"
    assert json.loads(metadata["config"]) == json.loads(json.dumps(BiDAStereoConfig.compact().to_dict()))
    assert metadata["flow"] == "dis"
    assert json.loads(metadata["recommended"]) == RECOMMENDED
    assert json.loads(metadata["metadata"]) == METADATA
    tensors = load_file(str(trained_file))
    expected = join_checkpoint({"stereo": network.state_dict()})
    assert sorted(tensors) == sorted(expected)
    assert not [key for key in tensors if key.startswith("raft.")]
    for key, value in tensors.items():
        assert value.dtype == (torch.float16 if expected[key].is_floating_point() else expected[key].dtype), key
        assert torch.equal(value, expected[key].to(value.dtype)), key


def test_read_trained_metadata(trained_file: Path):
    trained = read_trained_metadata(trained_file)
    assert trained == TrainedMetadata(BiDAStereoConfig.compact(), "dis", RECOMMENDED, METADATA)
    with pytest.raises(dataclasses.FrozenInstanceError):
        trained.flow = "raft"  # type: ignore[misc]


def test_float32_files_are_exact(network: BiDAStereoNet, tmp_path: Path):
    path = save_trained_weights(tmp_path / "fp32.safetensors", network, flow="dis", recommended={}, dtype=torch.float32)
    model = StereoVideoModel.from_pretrained(path, device="cpu")
    for key, value in network.state_dict().items():
        assert torch.equal(model.network.state_dict()[key], value), key
    assert model.recommended == {} and model.metadata == {}


@pytest.mark.parametrize(
    "options, error, message",
    [
        ({"recommended": {"iters": 4, "stride": 2}}, InputError, r"unknown key 'stride' \(allowed: iters, window"),
        ({"recommended": {"iters": 3}}, InputError, "iters must be an even integer >= 2, got 3"),
        ({"recommended": {"carry_state": "yes"}}, InputError, "carry_state must be"),
        ({"recommended": {"window": 4, "overlap": 4}}, InputError, "overlap"),
        ({"recommended": {"schedule": "official", "carry_state": True}}, InputError, "carry_state=True needs"),
        ({"metadata": {"when": object()}}, InputError, "metadata must be JSON-serialisable"),
        ({"metadata": {"epe": float("nan")}}, InputError, "metadata must be JSON-serialisable"),
        ({"flow": "raft"}, InputError, "without RAFT weights"),
        ({"flow": ""}, InputError, "flow must name the flow backend"),
        ({"dtype": torch.int8}, InputError, "floating-point torch.dtype"),
    ],
)
def test_save_refuses_bad_arguments_and_writes_nothing(network, tmp_path: Path, options, error, message):
    arguments = {"flow": "dis", "recommended": RECOMMENDED} | options
    with pytest.raises(error, match=message):
        save_trained_weights(tmp_path / "bad.safetensors", network, **arguments)
    assert not list(tmp_path.iterdir())


def test_save_needs_the_safetensors_suffix_and_overwrite(network, trained_file: Path, tmp_path: Path):
    with pytest.raises(CheckpointError, match="written as .safetensors"):
        save_trained_weights(tmp_path / "model.pth", network, flow="dis", recommended={})
    with pytest.raises(OutputExistsError):
        save_trained_weights(trained_file, network, flow="dis", recommended={})
    copy = tmp_path / "copy.safetensors"
    shutil.copy(trained_file, copy)
    save_trained_weights(copy, network, flow="dis", recommended={"iters": 6}, overwrite=True)
    assert read_trained_metadata(copy).recommended == {"iters": 6}


@pytest.mark.parametrize(
    "fields, message",
    [
        ({"config": "{not json"}, "'config' metadata field is not valid JSON"),
        ({"config": json.dumps({"stereo": {}})}, "'config' metadata field does not describe a BiDAStereoConfig"),
        ({"recommended": "[1, 2"}, "'recommended' metadata field is not valid JSON"),
        ({"recommended": json.dumps({"speed": "max"})}, "'recommended' metadata field is invalid: unknown key 'speed'"),
        ({"metadata": "{"}, "'metadata' metadata field is not valid JSON"),
        ({"metadata": "[]"}, "'metadata' metadata field must be a JSON object, got list"),
        ({"format_version": "2"}, "'format_version' metadata field is '2', but this version of bidastereo reads"),
        ({"flow": None}, "without its 'flow' metadata field"),
    ],
)
def test_corrupt_metadata_is_one_clear_error(trained_file: Path, tmp_path: Path, fields, message):
    path = rewrite(trained_file, tmp_path / "corrupt.safetensors", **fields)
    for read in (read_trained_metadata, lambda p: StereoVideoModel.from_pretrained(p, device="cpu")):
        with pytest.raises(CheckpointError, match=message) as info:
            read(path)
        assert str(path) in str(info.value)


def test_other_checkpoints_have_no_metadata_and_load_as_before(tmp_path: Path, trained_file: Path):
    torch.manual_seed(0)
    config = tiny_config()
    state = join_checkpoint({"raft": RAFT(config.raft).state_dict(), "stereo": BiDAStereoNet(config).state_dict()})
    plain = save_checkpoint(state, tmp_path / "plain.safetensors")
    torch.save(state, tmp_path / "authors.pth")
    unknown_format = rewrite(trained_file, tmp_path / "other.safetensors", format="pt")
    for path in (plain, tmp_path / "authors.pth", unknown_format):
        assert read_trained_metadata(path) is None
    model = StereoVideoModel.from_pretrained(plain, config=config, device="cpu")
    assert model.raft is not None and model.flow.name == "raft"
    assert model.recommended == {} and model.metadata == {}
    with pytest.raises(CheckpointError, match="does not match the BiDAStereo network"):
        StereoVideoModel.from_pretrained(plain, device="cpu")  # the default config, as before


# --------------------------------------------------------------------------------- loading
def test_round_trip_equals_the_network_cast_to_fp16(loaded, network, clip):
    assert loaded.raft is None and loaded.flow.name == "dis"
    assert loaded.config == BiDAStereoConfig.compact()
    assert loaded.recommended == RECOMMENDED and loaded.metadata == METADATA
    assert {value.dtype for value in loaded.network.state_dict().values()} == {torch.float32}
    rounded = BiDAStereoNet(BiDAStereoConfig.compact())
    rounded.load_state_dict({key: value.half().float() for key, value in network.state_dict().items()})
    in_memory = StereoVideoModel(rounded, None, flow="dis", device="cpu")
    expected = in_memory.predict(*clip, **EXPLICIT).disparity
    assert torch.equal(loaded.predict(*clip, **EXPLICIT).disparity, expected)


def test_from_pretrained_reads_the_file_once(trained_file: Path, monkeypatch: pytest.MonkeyPatch):
    reads = []
    original = model_module.read_checkpoint_with_metadata
    counting = lambda path: reads.append(path) or original(path)  # noqa: E731
    monkeypatch.setattr(model_module, "read_checkpoint_with_metadata", counting)
    StereoVideoModel.from_pretrained(trained_file, device="cpu")
    assert reads == [trained_file]


def test_a_config_other_than_the_files_is_refused(trained_file: Path):
    with pytest.raises(CheckpointError, match="another configuration than the config given") as info:
        StereoVideoModel.from_pretrained(trained_file, config=BiDAStereoConfig(), device="cpu")
    assert "stereo.hidden_dim: 64 in the file, 128 given" in str(info.value)
    same = StereoVideoModel.from_pretrained(trained_file, config=BiDAStereoConfig.compact(), device="cpu")
    assert same.config == BiDAStereoConfig.compact()


def test_raft_flow_without_raft_weights_is_one_clear_error(trained_file: Path, loaded, network):
    message = r"this checkpoint has no RAFT weights .*; use flow='dis' or your own FlowBackend"
    with pytest.raises(InputError, match=message):
        StereoVideoModel.from_pretrained(trained_file, flow="raft", device="cpu")
    with pytest.raises(InputError, match=message):
        StereoVideoModel(network, None, device="cpu")  # the constructor's default flow is "raft"

    def never_read():
        raise AssertionError("frames were read")
        yield

    with pytest.raises(InputError, match=message):
        loaded.predict(never_read(), never_read(), flow="raft")


# --------------------------------------------------------------------------------- recommended settings
def test_recommended_settings_are_used_and_reported(loaded, clip):
    result = loaded.predict(*clip)
    assert result.settings == RECOMMENDED | {"flow": "dis", "precision": "fp32", "allow_tf32": False, "device": "cpu"}
    assert [index for index, _ in loaded.stream(*clip, iters=2, window=1)] == [0, 1]


def test_given_settings_override_the_recommended_ones(loaded, clip):
    result = loaded.predict(*clip, iters=2, window=2, carry_state=True)
    # overlap 2 is recommended but does not fit a window of 2: max(1, 2 // 5) instead
    assert result.settings == {
        "iters": 2, "window": 2, "overlap": 1, "carry_state": True, "schedule": "stream",
        "flow": "dis", "precision": "fp32", "allow_tf32": False, "device": "cpu",
    }


@pytest.mark.parametrize(
    "given, used",
    [
        ({}, RECOMMENDED),
        ({"iters": 8}, RECOMMENDED | {"iters": 8}),
        ({"window": 30}, RECOMMENDED | {"window": 30}),  # the recommended overlap fits
        ({"window": 2}, RECOMMENDED | {"window": 2, "overlap": None}),  # it does not
        ({"overlap": 0, "carry_state": True}, RECOMMENDED | {"overlap": 0, "carry_state": True}),
        ({"schedule": "official"}, DEFAULTS | {"iters": 4, "window": 10, "schedule": "official"}),
    ],
)
def test_resolve_settings(given, used):
    assert resolve_settings(RECOMMENDED, **given) == used


def test_resolve_settings_without_recommendations_gives_the_old_defaults():
    assert resolve_settings({}) == DEFAULTS
    # an odd window is no kernel_size for "official"
    assert resolve_settings({"schedule": "official", "window": 9}) == DEFAULTS | {"schedule": "official"}
    assert resolve_settings({"window": 9}, schedule="official")["window"] == 20
    assert set(RECOMMENDED) == set(RECOMMENDED_KEYS)


def test_bad_settings_of_a_trained_model_are_still_rejected(loaded):
    with pytest.raises(InputError, match="iters must be an even integer >= 2"):
        loaded.predict(iter([]), iter([]), iters=3)
    with pytest.raises(InputError, match="carry_state=True needs schedule='stream'"):
        loaded.predict(iter([]), iter([]), schedule="official", carry_state=True)
    with pytest.raises(InputError, match="invalid recommended settings: unknown key 'fast'"):
        StereoVideoModel(BiDAStereoNet(BiDAStereoConfig.compact()), None, flow="dis", recommended={"fast": True})


# --------------------------------------------------------------------------------- the packaged entry
@pytest.mark.parametrize(
    "name, config, phrase",
    [
        ("bidastereo-compact", BiDAStereoConfig.compact().with_refinement(), "compact model trained by this library"),
        ("bidastereo-fast", BiDAStereoConfig.fast().with_refinement(), "fast model trained by this library"),
    ],
)
def test_the_registry_entries_of_the_packaged_models(name, config, phrase):
    entry = hub.PRETRAINED[name]
    assert name in hub.list_pretrained()
    assert entry.url is None and entry.packaged == entry.filename == f"{name}.safetensors"
    state = BiDAStereoNet(config).state_dict()
    assert entry.num_parameters == sum(value.numel() for value in state.values())
    for words in (phrase, "synthetic", "DIS"):
        assert words in entry.description


def test_the_packaged_name_without_its_file_is_a_clear_error(packaged: Path):
    with pytest.raises(CheckpointError, match="the packaged checkpoint 'bidastereo-compact' is missing") as info:
        StereoVideoModel.from_pretrained("bidastereo-compact", device="cpu")
    assert str(packaged / "bidastereo-compact.safetensors") in str(info.value)


def test_the_packaged_name_loads_without_network(packaged: Path, trained_file: Path, tmp_path: Path):
    shutil.copy(trained_file, packaged / "bidastereo-compact.safetensors")
    model = StereoVideoModel.from_pretrained("bidastereo-compact", device="cpu")
    assert model.raft is None and model.flow.name == "dis" and model.recommended == RECOMMENDED
    assert hub.resolve_checkpoint("bidastereo-compact") == packaged / "bidastereo-compact.safetensors"
    assert not (tmp_path / "cache").exists()


def test_an_invalid_packaged_file_is_named(packaged: Path, trained_file: Path):
    rewrite(trained_file, packaged / "bidastereo-compact.safetensors", config="{")
    with pytest.raises(CheckpointError, match="the packaged checkpoint 'bidastereo-compact' .* is not valid"):
        StereoVideoModel.from_pretrained("bidastereo-compact", device="cpu")


# --------------------------------------------------------------------------------- command line
def test_cli_predict_uses_and_records_the_recommended_settings(trained_file: Path, tmp_path: Path, capsys):
    left, right = write_folders(tmp_path)
    out = tmp_path / "out"
    arguments = ["predict", str(left), str(right), "--checkpoint", str(trained_file), "--out", str(out)]
    assert cli.main(arguments) == 0, capsys.readouterr().err
    recorded = json.loads((out / "predict.json").read_text())
    assert {key: recorded[key] for key in RECOMMENDED} == RECOMMENDED
    assert recorded["flow"] == "dis"
    assert sorted(path.name for path in (out / "disparity").iterdir()) == ["img0.npy", "img1.npy"]
    assert cli.main([*arguments, "--resume"]) == 0  # the same settings: nothing to do
    assert "nothing to do" in capsys.readouterr().out
    assert cli.main([*arguments, "--resume", "--iters", "2"]) == 2
    assert "iters: 4 then, 2 now" in capsys.readouterr().err
    assert cli.main([*arguments, "--overwrite", "--flow", "raft"]) == 2
    assert "has no RAFT weights" in capsys.readouterr().err


def test_cli_predict_with_the_packaged_name(packaged: Path, trained_file: Path, tmp_path: Path, capsys):
    left, right = write_folders(tmp_path)
    out = tmp_path / "out"
    arguments = ["predict", str(left), str(right), "--checkpoint", "bidastereo-compact", "--out", str(out)]
    assert cli.main(arguments) == 2
    assert "the packaged checkpoint 'bidastereo-compact' is missing" in capsys.readouterr().err
    assert not out.exists()
    shutil.copy(trained_file, packaged / "bidastereo-compact.safetensors")
    assert cli.main([*arguments, "--iters", "2"]) == 0, capsys.readouterr().err
    recorded = json.loads((out / "predict.json").read_text())
    assert recorded["checkpoint"] == "bidastereo-compact"
    assert recorded["iters"] == 2 and recorded["window"] == 10 and recorded["flow"] == "dis"

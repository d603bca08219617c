"""StereoVideoModel: golden agreement through the public API, input checking, result object."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from model_helpers import tiny_config, tiny_model

from bidastereo import FlowBackendError, InputError, ShapeError, StereoVideoModel
from bidastereo.network import RAFT, BiDAStereoNet


@pytest.fixture(scope="module")
def random_model():
    """A narrow, randomly initialised model: the same computation, for behaviour, not numerics."""
    return tiny_model()


def clip(frames=3, height=40, width=48, seed=0):
    generator = torch.Generator().manual_seed(seed)
    return (
        torch.randint(0, 256, (frames, 3, height, width), generator=generator, dtype=torch.uint8),
        torch.randint(0, 256, (frames, 3, height, width), generator=generator, dtype=torch.uint8),
    )


@pytest.mark.golden
@pytest.mark.parametrize("layout", ["tensor", "numpy"])
def test_predict_reproduces_the_authors_disparity(reference_model, golden_forward, layout):
    left, right = golden_forward["left"], golden_forward["right"]
    if layout == "numpy":
        left, right = left.permute(0, 2, 3, 1).numpy(), right.permute(0, 2, 3, 1).numpy()
    result = reference_model.predict(left, right, iters=4)
    assert result.disparity.dtype == torch.float32 and result.disparity.device.type == "cpu"
    error = (result.disparity - golden_forward["disparity"].abs()).abs()
    assert error.max() <= 1e-3 and error.mean() <= 1e-4


def test_result_reports_its_settings(random_model):
    left, right = clip()
    result = random_model.predict(left, right, iters=2)
    assert result.disparity.shape == (3, 40, 48)
    assert (result.disparity >= 0).all() and torch.isfinite(result.disparity).all()
    assert result.num_frames == 3 and result.frames_per_second > 0
    assert result.settings == {
        "iters": 2, "window": 20, "overlap": 4, "carry_state": False, "schedule": "stream", "flow": "raft",
        "precision": "fp32", "allow_tf32": False, "device": "cpu",
    }


@pytest.mark.parametrize("size", [(1, 1), (8, 8), (20, 30), (33, 97), (130, 40)])
def test_small_and_odd_frames_work_and_are_finite(random_model, size):
    """Padded sides under 128 px make the authors' RAFT return NaN; here they are padded further."""
    left, right = clip(2, *size)
    disparity = random_model.predict(left, right, iters=2).disparity
    assert disparity.shape == (2, *size) and torch.isfinite(disparity).all()


def test_full_size_network_on_tiny_frames_is_finite():
    torch.manual_seed(0)
    model = StereoVideoModel(BiDAStereoNet(), RAFT(), device="cpu")
    left, right = clip(2, 5, 7)
    assert torch.isfinite(model.predict(left, right, iters=2).disparity).all()


def test_a_single_frame_works(random_model):
    left, right = clip(1)
    disparity = random_model.predict(left, right, iters=2).disparity
    assert disparity.shape == (1, 40, 48) and torch.isfinite(disparity).all()


def test_uint8_float_and_layouts_agree(random_model):
    left, right = clip(2)
    reference = random_model.predict(left, right, iters=2).disparity
    as_float = random_model.predict(left.float(), right.double(), iters=2).disparity
    channels_last = random_model.predict(left.permute(0, 2, 3, 1).numpy(), right.permute(0, 2, 3, 1).numpy(), iters=2).disparity
    frames = random_model.predict(list(left), (f.permute(1, 2, 0).numpy() for f in right), iters=2).disparity
    for other in (as_float, channels_last, frames):
        assert torch.equal(other, reference)


def _frames_then_fail():
    yield np.zeros((40, 48, 3), np.uint8)
    yield np.zeros((40, 48, 3), np.uint8)


@pytest.mark.outside_annotations
@pytest.mark.parametrize(
    "left, right, error, message",
    [
        (torch.zeros(2, 3, 8, 8), torch.zeros(3, 3, 8, 8), InputError, "left has 2 frames, right has 3"),
        (torch.zeros(2, 3, 8, 8), torch.zeros(2, 3, 8, 9), ShapeError, r"left is \(8, 8\) but right is \(8, 9\)"),
        (torch.zeros(0, 3, 8, 8), torch.zeros(0, 3, 8, 8), InputError, "left video has no frames"),
        ([], [], InputError, "the videos have no frames"),
        (torch.zeros(3, 8, 8), torch.zeros(3, 8, 8), ShapeError, r"left video has shape \(3, 8, 8\)"),
        (torch.zeros(2, 4, 8, 8), torch.zeros(2, 4, 8, 8), ShapeError, "3 RGB channels"),
        (torch.zeros(2, 3, 8, 8, dtype=torch.int32), torch.zeros(2, 3, 8, 8), InputError, "dtype torch.int32"),
        (np.zeros((2, 8, 8, 3), np.uint16), np.zeros((2, 8, 8, 3), np.uint16), InputError, "dtype uint16"),
        (torch.full((2, 3, 8, 8), 300.0), torch.zeros(2, 3, 8, 8), InputError, r"values in \[300, 300\]"),
        (torch.full((2, 3, 8, 8), -1.0), torch.zeros(2, 3, 8, 8), InputError, "expected RGB in"),
        (torch.zeros(2, 3, 8, 8), torch.full((2, 3, 8, 8), float("nan")), InputError, "right video contains NaN"),
        (torch.zeros(2, 3, 8, 8), torch.full((2, 3, 8, 8), float("inf")), InputError, "NaN or infinite"),
        (iter([torch.zeros(3, 8, 8)] * 3), iter([torch.zeros(3, 8, 8)] * 2), InputError, "right video ended after 2 frames but left has more"),
        (iter([torch.zeros(3, 8, 8), torch.zeros(3, 8, 9)]), iter([torch.zeros(3, 8, 8)] * 2), ShapeError, r"left frame 1 is \(8, 9\)"),
        (iter([torch.zeros(8, 8)]), iter([torch.zeros(8, 8)]), ShapeError, r"left frame 0 has shape \(8, 8\)"),
        ("left.mp4", "right.mp4", InputError, "left video is a str"),
        (iter([[1, 2, 3]]), iter([[1, 2, 3]]), InputError, "left frame 0 is a list"),
    ],
)
def test_bad_input_gets_one_clear_error(random_model, left, right, error, message):
    with pytest.raises(error, match=message):
        random_model.predict(left, right, iters=2)


@pytest.mark.outside_annotations
@pytest.mark.parametrize(
    "options, error, message",
    [
        ({"iters": 3}, InputError, "iters must be an even integer >= 2, got 3 (half of them run at 1/16 and 1/8)"),
        ({"iters": 0}, InputError, "iters must be an even integer >= 2, got 0 (half of them run at 1/16 and 1/8)"),
        ({"window": 0}, InputError, "window must be an integer >= 1, got 0"),
        (
            {"window": 5, "overlap": 5},
            InputError,
            "overlap must be in [0, 4] (0 <= overlap < window) for window 5, got 5",
        ),
        ({"schedule": "fastest"}, InputError, "unknown schedule 'fastest'; valid names: 'stream', 'official', 'online'"),
        (
            {"schedule": "official", "window": 4, "carry_state": True},
            InputError,
            "carry_state=True needs schedule='stream' or 'online': the official schedule's windows are independent",
        ),
        ({"carry_state": "yes"}, InputError, "carry_state must be True, False or None, got 'yes'"),
        ({"flow": "nope"}, FlowBackendError, "unknown flow backend 'nope'; registered backends: 'dis', 'raft'"),
        ({"progress": 3}, InputError, "progress must be True, False, None or a callable, got int"),
    ],
)
def test_bad_settings_are_rejected_before_any_work(random_model, options, error, message):
    def never_read():
        raise AssertionError("frames were read")
        yield

    with pytest.raises(error, match=f"^{re.escape(message)}$"):
        random_model.predict(never_read(), never_read(), **options)


def test_progress_callback_sees_every_frame(random_model):
    left, right = clip(3)
    seen = []
    random_model.predict(left, right, iters=2, window=2, overlap=1, progress=lambda done, total: seen.append((done, total)))
    assert seen == [(1, 3), (2, 3), (3, 3)]


def test_progress_bar(random_model, capsys):
    left, right = clip(2)
    random_model.predict(left, right, iters=2, progress=True)
    assert "2/2" in capsys.readouterr().err


def test_an_iterable_of_pairs_is_accepted(random_model):
    left, right = clip(3)
    reference = random_model.predict(left, right, iters=2).disparity
    pairs = ((l.permute(1, 2, 0).numpy(), r.permute(1, 2, 0).numpy()) for l, r in zip(left, right))
    assert torch.equal(random_model.predict(pairs, iters=2).disparity, reference)
    assert [i for i, _ in random_model.stream(list(zip(left, right)), iters=2)] == [0, 1, 2]


@pytest.mark.outside_annotations
@pytest.mark.parametrize(
    "pairs, message",
    [
        (torch.zeros(2, 3, 8, 8), "with right=None, left must be an iterable of \\(left, right\\) frame pairs"),
        ([(torch.zeros(3, 8, 8),)], "item 0 of the frame pairs is a tuple, not a \\(left, right\\) pair"),
        ([(torch.zeros(3, 8, 8), torch.zeros(3, 8, 9))], r"frame 0: left is \(8, 8\) but right is \(8, 9\)"),
        ([(torch.zeros(3, 8, 8),) * 2, (torch.zeros(3, 9, 8),) * 2], r"frame 1 is \(9, 8\) \(H, W\) but earlier frames are \(8, 8\)"),
        ([], "the videos have no frames"),
    ],
)
def test_bad_pairs_get_one_clear_error(random_model, pairs, message):
    with pytest.raises(InputError, match=message):
        random_model.predict(pairs, iters=2)


def test_stream_is_lazy_and_ordered(random_model):
    left, right = clip(7)
    read = []

    def frames(video, name):
        for index, frame in enumerate(video):
            read.append((name, index))
            yield frame

    stream = random_model.stream(frames(left, "left"), frames(right, "right"), iters=2, window=3, overlap=1)
    assert read == []  # nothing is read before the first output is asked for
    first_index, first = next(stream)
    assert first_index == 0 and first.shape == (40, 48)
    assert len(read) < 2 * 7  # the first output came before the whole video was read
    assert [i for i, _ in stream] == list(range(1, 7))


def test_result_depth_is_focal_times_baseline_over_disparity(random_model):
    left, right = clip(2)
    result = random_model.predict(left, right, iters=2)
    depth = result.depth(focal_px=500.0, baseline=0.1)
    valid = result.disparity > 0
    torch.testing.assert_close(depth[valid], 50.0 / result.disparity[valid])
    assert (depth[~valid] == 0).all()


@pytest.mark.parametrize(
    "device, message",
    [
        ("tpu", "unknown device 'tpu'"),
        ("meta", "device 'meta' is not supported"),
        pytest.param("cuda", "CUDA is not available", marks=pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA present")),
        pytest.param("mps", "MPS is not available", marks=pytest.mark.skipif(torch.backends.mps.is_available(), reason="MPS present")),
    ],
)
def test_unavailable_devices_are_refused_clearly(device, message):
    with pytest.raises(InputError, match=message):
        StereoVideoModel(BiDAStereoNet(tiny_config()), RAFT(tiny_config().raft), device=device)


@pytest.mark.parametrize("dtype", [">f4", np.longdouble, ">f8", np.float16])
def test_any_float_numpy_dtype_is_accepted(random_model, dtype):
    left, right = clip(2)
    reference = random_model.predict(left, right, iters=2).disparity
    as_numpy = [x.permute(0, 2, 3, 1).numpy().astype(dtype) for x in (left, right)]
    torch.testing.assert_close(random_model.predict(*as_numpy, iters=2).disparity, reference, atol=1e-4, rtol=0)


def test_carry_state_is_off_unless_asked(random_model):
    left, right = clip()
    default = random_model.predict(left, right, iters=2, window=2, overlap=1)
    independent = random_model.predict(left, right, iters=2, window=2, overlap=1, carry_state=False)
    carried = random_model.predict(left, right, iters=2, window=2, overlap=1, carry_state=True)
    assert default.settings["carry_state"] is False and carried.settings["carry_state"] is True
    assert torch.equal(default.disparity, independent.disparity)
    assert not torch.equal(default.disparity, carried.disparity)

"""GPU smoke check: the CUDA paths that the CPU test suite cannot run, in one script (docs/gpu.md).

Parts, each printing what it measured or why it was skipped (the exit status is 1 if one failed):

* ``device``: the GPU, its compute capability, whether it runs bf16 without emulation, the TF32 flags;
* ``exactness``: ``bidastereo-compact`` on the quick-start clip, CPU fp32 against CUDA fp32 with
  TF32 off (the default) and on (``allow_tf32=True``);
* ``precisions``: bf16 and fp16 against fp32 on the device;
* ``memory``: the full network with random weights at 720p and 1080p, RAFT and DIS flows: peak
  memory against ``bidastereo.memory``'s estimates, seconds per frame, out-of-memory caught;
* ``training``: 3 steps in bf16 and in fp16 with a checkpoint each step, and a run resumed from
  step 2 against an uninterrupted one;
* ``ray``: ``predict_many`` with 0, 1 and auto GPUs per task, and the device each job ran on.

On one GPU it takes a few minutes. ``--tiny`` runs every part at sizes too small to mean
anything, on any machine, in under a minute, so that the script cannot rot (the test suite runs
``--tiny --device cpu``: the CUDA parts are skipped with their reason)::

    python benchmarks/gpu_smoke.py --json gpu-smoke.json      # on the GPU machine
    python benchmarks/gpu_smoke.py --tiny --device cpu
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import tempfile
import time
import traceback
import warnings
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch


class Skipped(Exception):
    """A part, or a case of one, that cannot run here; the message says why."""


def narrow_config():
    """A BiDAStereo of about 1% of the width, for ``--tiny``: the same computation, in milliseconds."""
    from bidastereo.config import BiDAStereoConfig, EncoderConfig, RAFTConfig, StereoConfig

    encoder = EncoderConfig(widths=(8, 8, 8), output_dim=32)
    raft = RAFTConfig(encoder=encoder, hidden_dim=16, context_dim=16, motion_corr_dims=(16, 16), motion_flow_dims=(8, 8),
                      head_dim=16, motion_dim=16, iters=2)  # fmt: skip
    stereo = StereoConfig(encoder=encoder, hidden_dim=16, context_dim=16, motion_state_dim=4, motion_dim=16, corr_group_dim=8,
                          motion_corr_dim=16, motion_flow_dims=(8, 8), head_dim=16)  # fmt: skip
    return BiDAStereoConfig(raft=raft, stereo=stereo)


@dataclass(frozen=True)
class Sizes:
    """How big each part runs."""

    clip_frames: int  # frames of the quick-start clip compared across devices and precisions
    clip_size: tuple[int, int] | None  # None: the clip's own 256x320
    iters: int
    memory: tuple[tuple[str, int, int], ...]  # (name, height, width) of the memory runs
    memory_frames: int  # one window of that many frames
    train_size: tuple[int, int, int]  # (frames, height, width) of a training clip
    train_iters: int
    train_steps: int  # a checkpoint each step; the run is resumed from the one before the last
    ray_frames: int
    narrow: bool = False  # the memory and training parts run narrow_config(), not the full and compact networks


FULL = Sizes(
    clip_frames=10, clip_size=None, iters=20, memory=(("720p", 720, 1280), ("1080p", 1080, 1920)), memory_frames=10,
    train_size=(5, 128, 160), train_iters=6, train_steps=3, ray_frames=10,
)
TINY = Sizes(
    clip_frames=3, clip_size=(64, 96), iters=2, memory=(("tiny", 128, 128),), memory_frames=2,
    train_size=(2, 32, 32), train_iters=2, train_steps=2, ray_frames=3, narrow=True,
)


# --------------------------------------------------------------------------------- helpers
def tf32_flags() -> dict[str, object]:
    """What decides TF32 for cuDNN convolutions and cuBLAS products (the per-operator API of
    PyTorch 2.9 and later, else the legacy flags)."""
    if hasattr(torch.backends.cudnn, "conv"):
        return {"cudnn.conv.fp32_precision": torch.backends.cudnn.conv.fp32_precision,
                "cuda.matmul.fp32_precision": torch.backends.cuda.matmul.fp32_precision}  # fmt: skip
    return {"cudnn.allow_tf32": torch.backends.cudnn.allow_tf32, "cuda.matmul.allow_tf32": torch.backends.cuda.matmul.allow_tf32}


def runs(precision: str, device: torch.device) -> str:
    """``"yes"``, or why ``precision`` cannot run on ``device`` (bidastereo's own check)."""
    from bidastereo.errors import InputError
    from bidastereo.precision import check_precision

    try:
        check_precision(precision, device)
    except InputError as error:
        return f"no: {error}"
    return "yes"


def quick_start_clip(sizes: Sizes) -> tuple[torch.Tensor, torch.Tensor]:
    """The first frames of the README's quick-start clip, ``[T, 3, H, W]`` uint8 (resized for ``--tiny``)."""
    from bidastereo.training.synthetic import QUICK_START, generate_clip

    options = replace(QUICK_START, frames=sizes.clip_frames)
    if sizes.clip_size is not None:
        options = replace(options, height=sizes.clip_size[0], width=sizes.clip_size[1], disparity_range=(1.0, 12.0))
    clip = generate_clip(0, options)
    return (torch.from_numpy(clip.left).permute(0, 3, 1, 2).contiguous(),
            torch.from_numpy(clip.right).permute(0, 3, 1, 2).contiguous())  # fmt: skip


def difference(a: torch.Tensor, b: torch.Tensor) -> str:
    error = (a - b).abs()
    return f"max |difference| {float(error.max()):.3g} px, mean {float(error.mean()):.3g} px"


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


# --------------------------------------------------------------------------------- parts
def device_part(device: torch.device, sizes: Sizes) -> dict[str, object]:
    from bidastereo.memory import available_memory

    found: dict[str, object] = {"device": str(device), "torch": torch.__version__}
    if device.type == "cuda":
        major, minor = torch.cuda.get_device_capability(device)
        found |= {
            "name": torch.cuda.get_device_name(device),
            "capability": f"{major}.{minor}",
            "memory_gib": round(torch.cuda.get_device_properties(device).total_memory / 2**30, 1),
            "torch.cuda.is_bf16_supported() (counts emulation)": torch.cuda.is_bf16_supported(),
        }
    free = available_memory(device)
    found |= {
        "free_gib": None if free is None else round(free / 2**30, 1),
        "bf16": runs("bf16", device),
        "fp16": runs("fp16", device),
        "tf32 (PyTorch's settings; predict turns it off for fp32)": tf32_flags(),
    }
    for key, value in found.items():
        print(f"{key}: {value}")
    return found


def exactness_part(device: torch.device, sizes: Sizes) -> dict[str, object]:
    from bidastereo import StereoVideoModel

    if device.type != "cuda":
        raise Skipped(f"compares the CPU against CUDA, and the device is {device}")
    left, right = quick_start_clip(sizes)
    options = {"iters": sizes.iters}
    cpu = StereoVideoModel.from_pretrained("bidastereo-compact", device="cpu").predict(left, right, **options).disparity
    model = StereoVideoModel.from_pretrained("bidastereo-compact", device=device)
    found = {}
    for allow_tf32 in (False, True):
        gpu = model.predict(left, right, allow_tf32=allow_tf32, **options).disparity
        again = model.predict(left, right, allow_tf32=allow_tf32, **options).disparity
        label = f"CUDA fp32, allow_tf32={allow_tf32}"
        found[label] = {"against the CPU": difference(gpu, cpu), "run twice": difference(again, gpu),
                        "bit for bit as the CPU": bool(torch.equal(gpu, cpu))}  # fmt: skip
        print(f"{label}: against the CPU {found[label]['against the CPU']}; run twice {found[label]['run twice']}")
    return found


def precisions_part(device: torch.device, sizes: Sizes) -> dict[str, object]:
    from bidastereo import StereoVideoModel

    left, right = quick_start_clip(sizes)
    model = StereoVideoModel.from_pretrained("bidastereo-compact", device=device)
    exact = model.predict(left, right, iters=sizes.iters)
    found = {}
    for precision in ("bf16", "fp16"):
        can = runs(precision, device)
        if can != "yes":
            found[precision] = f"skipped: {can}"
        else:
            result = model.predict(left, right, iters=sizes.iters, precision=precision)
            speed = result.frames_per_second / exact.frames_per_second
            found[precision] = f"{difference(result.disparity, exact.disparity)}; {speed:.2f}x fp32's frames/s"
        print(f"{precision} against fp32: {found[precision]}")
    return found


def memory_part(device: torch.device, sizes: Sizes) -> dict[str, object]:
    from bidastereo import StereoVideoModel
    from bidastereo.memory import (
        FREE_MEMORY_SHARE,
        available_memory,
        raft_batch_bytes,
        raft_pairs_that_fit,
        stereo_window_bytes,
    )
    from bidastereo.network import RAFT, BiDAStereoNet
    from bidastereo.ops import Padding

    torch.manual_seed(0)
    config = narrow_config() if sizes.narrow else None
    model = StereoVideoModel(BiDAStereoNet(config), RAFT(config.raft if config else None), device=device)
    found = {}
    for name, height, width in sizes.memory:
        padding = Padding.for_size(height, width, model.config.pad_multiple, model.config.min_padded_size)
        padded = padding.padded_size(height, width)
        frames = sizes.memory_frames
        generator = torch.Generator().manual_seed(1)
        left, right = (torch.randint(0, 256, (frames, 3, height, width), generator=generator, dtype=torch.uint8) for _ in "lr")
        for flow in ("raft", "dis"):
            label = f"{name} ({height}x{width}), {flow}, window of {frames}"
            estimate = stereo_window_bytes(*padded, frames, config=model.config)
            free = available_memory(device)
            budget = None if free is None else int(FREE_MEMORY_SHARE * free)
            pairs = raft_pairs_that_fit(*padded, budget, config=model.config.raft)
            row: dict[str, object] = {"estimate_gib (stereo window)": round(estimate / 2**30, 2)}
            if flow == "raft":
                batch = raft_batch_bytes(*padded, pairs, model.config.raft)
                row |= {"raft_pairs_per_batch (at the start)": pairs, "estimate_gib (RAFT batch)": round(batch / 2**30, 2)}
            if device.type == "cuda":
                torch.cuda.empty_cache()
                torch.cuda.reset_peak_memory_stats(device)
            try:
                synchronize(device)
                start = time.perf_counter()
                model.predict(left, right, iters=sizes.iters, window=frames, flow=flow)
                synchronize(device)
                row["seconds_per_frame"] = round((time.perf_counter() - start) / frames, 3)
            except torch.cuda.OutOfMemoryError as error:
                row["out_of_memory"] = str(error).splitlines()[0]
            if device.type == "cuda":
                row["peak_gib (torch.cuda.max_memory_allocated)"] = round(torch.cuda.max_memory_allocated(device) / 2**30, 2)
            found[label] = row
            print(f"{label}: " + ", ".join(f"{key} {value}" for key, value in row.items()))
    return found


def training_part(device: torch.device, sizes: Sizes) -> dict[str, object]:
    from bidastereo.errors import InputError
    from bidastereo.training import LOG_NAME, Recipe, Trainer

    frames, height, width = sizes.train_size
    found = {}
    with tempfile.TemporaryDirectory() as folder:
        config = "compact"
        if sizes.narrow:
            config = str(Path(folder) / "narrow.json")
            Path(config).write_text(json.dumps(narrow_config().to_dict()))
        for precision in ("bf16", "fp16"):
            recipe = Recipe(
                config=config, steps=sizes.train_steps, frames=frames, height=height, width=width, iters=sizes.train_iters,
                precision=precision, checkpoint_every=1, validation_clips=1, validate_every=3,
            )  # fmt: skip
            try:
                whole = Trainer(recipe, Path(folder) / precision / "whole", device=device)
            except InputError as error:
                found[precision] = f"skipped: {error}"
                print(f"{precision}: {found[precision]}")
                continue
            whole.run(progress=False)
            first = Trainer(recipe, Path(folder) / precision / "split", device=device)
            first.run(progress=False, until=lambda: first.state.step >= sizes.train_steps - 1)
            resumed = Trainer(recipe, Path(folder) / precision / "split", device=device)
            resumed_at = resumed.state.step
            resumed.run(progress=False)
            log = [json.loads(line) for line in (Path(folder) / precision / "split" / LOG_NAME).read_text().splitlines()]
            expected, actual = whole.state.network.state_dict(), resumed.state.network.state_dict()
            largest = max(float((expected[key].float() - actual[key].float()).abs().max()) for key in expected)
            found[precision] = {
                "resumed at step": resumed_at, "final step": resumed.state.step,
                "losses": [round(record["loss"], 4) for record in log],
                "skipped steps": [record["step"] for record in log if record.get("skipped")],
                "largest |weight difference| against an uninterrupted run": largest,
            }  # fmt: skip
            print(f"{precision}: {found[precision]}")
    return found


def ray_part(device: torch.device, sizes: Sizes) -> dict[str, object]:
    if importlib.util.find_spec("ray") is None:
        raise Skipped('Ray is not installed (pip install ".[ray]")')
    from bidastereo.apps.distributed import Job, local_cluster, predict_many
    from bidastereo.io import write_rgb_png

    left, right = quick_start_clip(replace(sizes, clip_frames=sizes.ray_frames))
    found: dict[str, object] = {}
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        for side, frames in (("left", left), ("right", right)):
            (root / side).mkdir()
            for index, frame in enumerate(frames):
                write_rgb_png(root / side / f"{index:04d}.png", np.ascontiguousarray(frame.permute(1, 2, 0).numpy()))
        with local_cluster(num_cpus=2):
            import ray

            cluster_gpus = ray.cluster_resources().get("GPU", 0)
            print(f"local cluster: {ray.cluster_resources().get('CPU', 0):g} CPUs, {cluster_gpus:g} GPUs")
            for gpus in (0.0, 1.0, None):
                label = f"gpus_per_task={'auto' if gpus is None else gpus}"
                if gpus and cluster_gpus < gpus:
                    found[label] = "skipped: the cluster has no GPU"
                elif gpus is None and not cluster_gpus:
                    found[label] = "skipped: auto is 0 on a cluster without GPUs (the first run)"
                else:
                    job = Job(root / "left", root / "right", root / f"out-{label}")
                    (result,) = predict_many([job], "bidastereo-compact", gpus_per_task=gpus, iters=sizes.iters, num_cpus=2)
                    found[label] = {"status": result.status, "error": result.error, "devices": list(result.devices)}
                print(f"{label}: {found[label]}")
    return found


PARTS: dict[str, Callable[[torch.device, Sizes], dict[str, object]]] = {
    "device": device_part,
    "exactness": exactness_part,
    "precisions": precisions_part,
    "memory": memory_part,
    "training": training_part,
    "ray": ray_part,
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", help="default: cuda if available, else cpu")
    parser.add_argument("--tiny", action="store_true", help="every part at tiny sizes (a check of the script)")
    parser.add_argument("--parts", nargs="+", choices=list(PARTS), default=list(PARTS))
    parser.add_argument("--json", type=Path, help="write the results and the machine here")
    args = parser.parse_args(argv)
    # A skipped first step (fp16's loss scaler, oneDNN's bf16 temporal convolutions) is reported by the trainer itself.
    warnings.filterwarnings("ignore", message=r"Detected call of `lr_scheduler.step\(\)` before `optimizer.step\(\)`")

    from bidastereo.machine import describe_machine, format_machine
    from bidastereo.model import resolve_device

    device = resolve_device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    sizes = TINY if args.tiny else FULL
    machine = describe_machine()
    print(f"measured on {format_machine(machine)}" + (" (--tiny: sizes too small to mean anything)" if args.tiny else ""))
    results: dict[str, object] = {}
    failed = []
    for name in args.parts:
        print(f"== {name}", flush=True)
        started = time.perf_counter()
        try:
            results[name] = PARTS[name](device, sizes)
        except Skipped as reason:
            results[name] = {"skipped": str(reason)}
            print(f"skipped: {reason}")
        except Exception as error:  # a smoke check reports every part, then fails
            traceback.print_exc()
            results[name] = {"failed": f"{type(error).__name__}: {error}"}
            failed.append(name)
            print(f"FAILED: {type(error).__name__}: {error}")
        print(f"({time.perf_counter() - started:.1f} s)", flush=True)
    if args.json:
        args.json.write_text(json.dumps({"machine": machine, "tiny": args.tiny, "results": results}, indent=2, default=str) + "\n")
    if failed:
        print(f"failed parts: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

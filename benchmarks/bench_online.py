"""What live use costs: the ``"online"`` schedule at lookahead 0, 1 and 2 against the offline stream.

On the ray-cast unseen family and the held-out clips of the training generator (the sets of
``benchmarks/quality.py``, built and scored by its functions), with a checkpoint (default
``bidastereo-compact``) at its recommended ``iters`` (and ``window``, unless ``--windows``), each
with ``carry_state`` off and on:

* EPE, TEPE (every pixel, ``strict=True``, as quality.py scores them);
* TEPE at the window boundaries of the method's own schedule (for ``"online"`` every pair of
  frames straddles two windows, so it is its TEPE) and at those of the offline stream schedule
  (the pairs where ``"stream"`` switches windows: what a causal schedule does there);
* edge-band EPE (within 2 px of a ground-truth depth edge);
* the seconds a push takes (median, p95; the pushes that refine a window), and its ratio to the
  offline stream's seconds per frame (``push_vs_offline``); ``--flops``: GFLOP per push after the
  first window (per frame for the stream), counted by ``torch.utils.flop_counter`` on one clip;
* per-frame latency in frames (``schedule.latency``) and in seconds, from the push of a frame to
  its disparity (median, p95), and frames/s.
  Pairs are pushed back to back, so the latency is compute only: a camera at ``f`` frames/s adds
  ``lookahead / f`` (waiting for the frames past it). For ``"stream"`` a frame is "pushed" when the
  engine reads it from the input.

``--warm-iters 0,2`` measures each online configuration with the whole window refined every push
(0, the exact schedule) and with warm starts (``warm_iters``; docs/streaming.md); ``--carry off``
leaves out the ``carry_state`` rows.

Prints a markdown table per set and saves every number with the machine it came from. Run by
hand on an idle machine, e.g.::

    python benchmarks/bench_online.py --json benchmarks/results/online.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from quality import layered_clips, mean_scores, scores, table, temporal_split, unseen_clips

from bidastereo import StereoVideoModel
from bidastereo.machine import describe_machine, format_machine
from bidastereo.inference.schedule import Schedule, make_schedule, plan
from bidastereo.training import TEST_SEED

COLUMNS = [
    "epe", "edge_epe", "tepe", "tepe_boundary", "tepe_stream_boundary", "gflop_per_push", "push_median_ms", "push_p95_ms",
    "push_vs_offline", "latency_frames", "latency_median_ms", "latency_p95_ms", "fps",
]


def owner_changes(schedule: Schedule, frames: int) -> np.ndarray:
    """For each consecutive pair ``(t, t + 1)``: True when the two frames' outputs come from different windows."""
    owner = np.empty(frames, int)
    for window, emitted in plan(schedule, frames):
        owner[[window.frames[position] for position in emitted]] = window.index
    return owner[:-1] != owner[1:]


def run_stream(model: StereoVideoModel, clip, settings: dict) -> tuple[np.ndarray, list[float], list[float], float]:
    """The offline stream schedule: disparities, each frame's read-to-output seconds, the seconds
    per frame (the total over the frames, as its "push"), and the total."""
    read_at: dict[int, float] = {}

    def pairs():
        for index, pair in enumerate(zip(clip.left, clip.right)):
            read_at[index] = time.perf_counter()
            yield pair

    started = time.perf_counter()
    outputs, latencies = [], []
    for index, disparity in model.stream(pairs(), **settings):
        latencies.append(time.perf_counter() - read_at[index])
        outputs.append(disparity)
    seconds = time.perf_counter() - started
    return torch.stack(outputs).numpy(), latencies, [seconds / len(outputs)] * len(outputs), seconds


def run_online(model: StereoVideoModel, clip, settings: dict) -> tuple[np.ndarray, list[float], list[float], float]:
    """The push API: disparities, each frame's push-to-disparity seconds, each push's seconds
    (those that refine a window: the first ``latency`` pushes only encode), and the total."""
    live = model.online(**settings)
    pushed_at: dict[int, float] = {}
    outputs: dict[int, torch.Tensor] = {}
    latencies: list[float] = []
    pushes: list[float] = []

    def collect(frames) -> None:
        for index, disparity in frames:
            latencies.append(time.perf_counter() - pushed_at.pop(index))
            outputs[index] = disparity

    started = time.perf_counter()
    for index, (left, right) in enumerate(zip(clip.left, clip.right)):
        pushed_at[index] = push_started = time.perf_counter()
        collect(live.push(left, right))
        if index >= live.latency:
            pushes.append(time.perf_counter() - push_started)
    collect(live.close())
    seconds = time.perf_counter() - started
    return torch.stack([outputs[index] for index in sorted(outputs)]).numpy(), latencies, pushes, seconds


def gflop_per_push(model: StereoVideoModel, clip, engine: str, settings: dict) -> float:
    """GFLOP (``torch.utils.flop_counter``: convolutions and matrix products) per push after the
    first window (online), or per frame (offline stream), on one clip."""
    from torch.utils.flop_counter import FlopCounterMode

    frames = len(clip.left)
    if engine == "stream":
        with FlopCounterMode(display=False) as counter:
            model.predict(clip.left, clip.right, **settings)
        return counter.get_total_flops() / frames / 1e9
    live = model.online(**settings)
    first = live.latency + 1  # pushes up to the first window's, which runs the whole cascade
    for index in range(first):
        live.push(clip.left[index], clip.right[index])
    with FlopCounterMode(display=False) as counter:
        for index in range(first, frames):
            live.push(clip.left[index], clip.right[index])
    live.close()
    return counter.get_total_flops() / (frames - first) / 1e9


def methods(
    model: StereoVideoModel, lookaheads: list[int], windows: list[int], warm: list[int], carry: list[bool]
) -> list[tuple[str, str, dict]]:
    """``(label, engine, settings)`` of every configuration: the offline stream, then online ones
    (for each ``warm_iters`` of ``warm``; a warm start carries every state, so only with carry off)."""
    recommended = model.recommended
    iters = recommended.get("iters", 20)
    stream = {"iters": iters, "window": recommended.get("window", 20), "overlap": recommended.get("overlap")}
    rows = []
    for carry_state in carry:
        state = "on" if carry_state else "off"
        rows.append((f"stream (offline), window {stream['window']}, carry {state}", "stream",
                     {**stream, "schedule": "stream", "carry_state": carry_state}))  # fmt: skip
        for warm_iters in warm if not carry_state else [0]:
            for window in windows:
                for lookahead in lookaheads:
                    refinement = "whole window" if not warm_iters else f"warm {warm_iters}"
                    label = f"online, lookahead {lookahead}, window {window}, {refinement}, carry {state}"
                    settings = {"iters": iters, "window": window, "lookahead": lookahead, "carry_state": carry_state,
                                "warm_iters": warm_iters}  # fmt: skip
                    rows.append((label, "online", settings))
    return rows


def measure_set(
    name: str, clips: list, model: StereoVideoModel, configurations: list, stream_window: dict, flops: bool
) -> dict:
    """Every configuration on ``clips``: the table printed and the numbers returned."""
    frames = clips[0].left.shape[0]
    stream_boundary = owner_changes(make_schedule("stream", stream_window["window"], stream_window["overlap"]), frames)
    rows = []
    offline_frame = None  # the offline stream's seconds per frame (the first configuration)
    for label, engine, settings in configurations:
        per_clip, latencies, pushes, seconds = [], [], [], 0.0
        if engine == "online":
            schedule = make_schedule("online", settings["window"], lookahead=settings["lookahead"])
        else:
            schedule = make_schedule("stream", settings["window"], settings["overlap"])
        own = owner_changes(schedule, frames)
        for clip in clips:
            run = run_online if engine == "online" else run_stream
            prediction, clip_latencies, clip_pushes, clip_seconds = run(model, clip, settings)
            latencies += clip_latencies
            pushes += clip_pushes
            seconds += clip_seconds
            own_split = temporal_split(prediction, clip.disparity, own)
            stream_split = temporal_split(prediction, clip.disparity, stream_boundary)
            per_clip.append({**scores(prediction, clip.disparity), "tepe_boundary": own_split["tepe_boundary"],
                             "tepe_stream_boundary": stream_split["tepe_boundary"]})  # fmt: skip
        milliseconds = np.array(latencies) * 1000
        push_ms = np.array(pushes) * 1000
        if engine == "stream" and offline_frame is None:
            offline_frame = float(np.median(push_ms))
        rows.append((label, {**mean_scores(per_clip), "latency_median_ms": float(np.median(milliseconds)),
                             "latency_p95_ms": float(np.percentile(milliseconds, 95)), "latency_frames": schedule.latency,
                             "push_median_ms": float(np.median(push_ms)), "push_p95_ms": float(np.percentile(push_ms, 95)),
                             "push_vs_offline": float(np.median(push_ms)) / offline_frame if offline_frame else float("nan"),
                             "gflop_per_push": gflop_per_push(model, clips[0], engine, settings) if flops else float("nan"),
                             "fps": len(latencies) / seconds, "settings": settings}))  # fmt: skip
        print(f"  {name}: {label} done", flush=True)
    print(f"\n{name}: {len(clips)} clips of {frames} frames at {clips[0].left.shape[1]}x{clips[0].left.shape[2]}")
    print(table(rows, COLUMNS) + "\n", flush=True)
    return {"clips": len(clips), "frames": frames, "size": list(clips[0].left.shape[1:3]),
            "rows": [{"method": label, **values} for label, values in rows]}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", default="bidastereo-compact")
    parser.add_argument("--unseen-clips", type=int, default=10, help="ray-cast clips (0: none)")
    parser.add_argument("--clips", type=int, default=10, help="held-out clips of the training generator (0: none)")
    parser.add_argument("--frames", type=int, default=20, help="frames per clip (20 or more)")
    parser.add_argument("--size", type=lambda s: tuple(int(v) for v in s.split("x")), default=(256, 320), help="HxW")
    parser.add_argument("--lookaheads", type=lambda s: [int(v) for v in s.split(",")], default=[0, 1, 2])
    parser.add_argument("--windows", type=lambda s: [int(v) for v in s.split(",")],
                        help="online windows (default: the checkpoint's recommended window)")
    parser.add_argument("--warm-iters", type=lambda s: [int(v) for v in s.split(",")], default=[0],
                        help="online warm_iters values (0: the whole window every push), e.g. 0,2,4")
    parser.add_argument("--carry", type=lambda s: [{"off": False, "on": True}[v] for v in s.split(",")],
                        default=[False, True], help="carry_state values: off,on (default both)")
    parser.add_argument("--flops", action="store_true", help="also count GFLOP per push (one clip; slow)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--json", type=Path, help="write every number here")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    model = StereoVideoModel.from_pretrained(args.checkpoint, device="cpu")
    stream_window = {"window": model.recommended.get("window", 20), "overlap": model.recommended.get("overlap")}
    configurations = methods(model, args.lookaheads, args.windows or [stream_window["window"]], args.warm_iters, args.carry)
    machine = describe_machine()
    print(f"machine: {format_machine(machine)}\n", flush=True)
    report = {"checkpoint": args.checkpoint, "recommended": model.recommended, "machine": machine,
              "date": time.strftime("%Y-%m-%d"), "command": "benchmarks/bench_online.py " + " ".join(sys.argv[1:]),
              "latency": "push to disparity, pairs pushed back to back (compute only)"}  # fmt: skip
    if args.unseen_clips:
        clips = unseen_clips(args.unseen_clips, args)
        report["unseen"] = measure_set("unseen (ray-cast)", clips, model, configurations, stream_window, args.flops)
    if args.clips:
        clips = layered_clips(TEST_SEED, args.clips, args)
        report["held_out"] = measure_set("held-out (training generator)", clips, model, configurations, stream_window,
                                         args.flops)  # fmt: skip
        report["held_out"]["seeds_from"] = TEST_SEED
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

"""What live use costs: the ``"online"`` schedule at lookahead 0, 1 and 2 against the offline stream.

On the ray-cast unseen family and the held-out clips of the training generator (the sets of
``benchmarks/quality.py``, built and scored by its functions), with ``bidastereo-compact`` at its
recommended ``iters`` (and ``window``, unless ``--windows``), each with ``carry_state`` off and on:

* EPE, TEPE (every pixel, ``strict=True``, as quality.py scores them);
* TEPE at the window boundaries of the method's own schedule (for ``"online"`` every pair of
  frames straddles two windows, so it is its TEPE) and at those of the offline stream schedule
  (the pairs where ``"stream"`` switches windows: what a causal schedule does there);
* per-frame latency, from the push of a frame to its disparity (median, p95), and frames/s.
  Pairs are pushed back to back, so the latency is compute only: a camera at ``f`` frames/s adds
  ``lookahead / f`` (waiting for the frames past it). For ``"stream"`` a frame is "pushed" when the
  engine reads it from the input.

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

COLUMNS = ["epe", "tepe", "tepe_boundary", "tepe_stream_boundary", "latency_median_ms", "latency_p95_ms", "fps"]


def owner_changes(schedule: Schedule, frames: int) -> np.ndarray:
    """For each consecutive pair ``(t, t + 1)``: True when the two frames' outputs come from different windows."""
    owner = np.empty(frames, int)
    for window, emitted in plan(schedule, frames):
        owner[[window.frames[position] for position in emitted]] = window.index
    return owner[:-1] != owner[1:]


def run_stream(model: StereoVideoModel, clip, settings: dict) -> tuple[np.ndarray, list[float], float]:
    """The offline stream schedule: disparities, each frame's read-to-output seconds, and the total."""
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
    return torch.stack(outputs).numpy(), latencies, time.perf_counter() - started


def run_online(model: StereoVideoModel, clip, settings: dict) -> tuple[np.ndarray, list[float], float]:
    """The push API: disparities, each frame's push-to-disparity seconds, and the total."""
    live = model.online(**settings)
    pushed_at: dict[int, float] = {}
    outputs: dict[int, torch.Tensor] = {}
    latencies: list[float] = []

    def collect(frames) -> None:
        for index, disparity in frames:
            latencies.append(time.perf_counter() - pushed_at.pop(index))
            outputs[index] = disparity

    started = time.perf_counter()
    for index, (left, right) in enumerate(zip(clip.left, clip.right)):
        pushed_at[index] = time.perf_counter()
        collect(live.push(left, right))
    collect(live.close())
    seconds = time.perf_counter() - started
    return torch.stack([outputs[index] for index in sorted(outputs)]).numpy(), latencies, seconds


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


def measure_set(name: str, clips: list, model: StereoVideoModel, configurations: list, stream_window: dict) -> dict:
    """Every configuration on ``clips``: the table printed and the numbers returned."""
    frames = clips[0].left.shape[0]
    stream_boundary = owner_changes(make_schedule("stream", stream_window["window"], stream_window["overlap"]), frames)
    rows = []
    for label, engine, settings in configurations:
        per_clip, latencies, seconds = [], [], 0.0
        if engine == "online":
            own = owner_changes(make_schedule("online", settings["window"], lookahead=settings["lookahead"]), frames)
        else:
            own = owner_changes(make_schedule("stream", settings["window"], settings["overlap"]), frames)
        for clip in clips:
            run = run_online if engine == "online" else run_stream
            prediction, clip_latencies, clip_seconds = run(model, clip, settings)
            latencies += clip_latencies
            seconds += clip_seconds
            own_split = temporal_split(prediction, clip.disparity, own)
            stream_split = temporal_split(prediction, clip.disparity, stream_boundary)
            per_clip.append({**scores(prediction, clip.disparity), "tepe_boundary": own_split["tepe_boundary"],
                             "tepe_stream_boundary": stream_split["tepe_boundary"]})  # fmt: skip
        milliseconds = np.array(latencies) * 1000
        rows.append((label, {**mean_scores(per_clip), "latency_median_ms": float(np.median(milliseconds)),
                             "latency_p95_ms": float(np.percentile(milliseconds, 95)),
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
        report["unseen"] = measure_set("unseen (ray-cast)", clips, model, configurations, stream_window)
    if args.clips:
        clips = layered_clips(TEST_SEED, args.clips, args)
        report["held_out"] = measure_set("held-out (training generator)", clips, model, configurations, stream_window)
        report["held_out"]["seeds_from"] = TEST_SEED
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

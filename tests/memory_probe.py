"""Peak resident memory of streaming N synthetic frames (a subprocess of test_streaming).

Usage: ``python memory_probe.py NUM_FRAMES [online|online-warm]`` prints the peak RSS in KiB;
``online`` pushes the frames one pair at a time into ``model.online(lookahead=1)`` instead,
``online-warm`` into ``model.online(lookahead=1, warm_iters=2)``. Frames come
from a generator, so the only thing that could grow with N is what the engine keeps.
"""

import resource
import sys

import torch
from model_helpers import tiny_model


def frames(count: int, seed: int):
    generator = torch.Generator().manual_seed(seed)
    for _ in range(count):
        yield torch.randint(0, 256, (3, 48, 64), generator=generator, dtype=torch.uint8)


def main() -> None:
    count = int(sys.argv[1])
    torch.set_num_threads(1)
    model = tiny_model()
    if sys.argv[2:] in (["online"], ["online-warm"]):
        warm = sys.argv[2] == "online-warm"
        live = model.online(lookahead=1, iters=2, window=4, carry_state=not warm, warm_iters=2 if warm else 0)
        emitted = sum(len(live.push(left, right)) for left, right in zip(frames(count, 1), frames(count, 2)))
        emitted += len(live.close())
    else:
        emitted = sum(1 for _ in model.stream(frames(count, 1), frames(count, 2), iters=2, window=4, overlap=1))
    if emitted != count:
        raise SystemExit(f"emitted {emitted} frames of {count}")
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


if __name__ == "__main__":
    main()

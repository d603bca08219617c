"""Many videos: one :class:`bidastereo.apps.jobs.PredictionJob` per video, run on a Ray cluster
(``bidastereo predict-many`` from Python), or one after another in this process without Ray.

Run ``python examples/many_videos.py [OUT]``: it writes three small synthetic clips, makes a job
for each (the files ``bidastereo predict`` writes, ``predict.json`` included), and runs them.
"""

from __future__ import annotations

import importlib.util
import sys
import tempfile
from pathlib import Path

from bidastereo.apps.jobs import OutputOptions, PredictionJob, run_prediction
from bidastereo.training.synthetic import SceneOptions, generate_clip, save_clip


def main(root: Path) -> None:
    jobs = []
    for number in range(3):
        clip = save_clip(generate_clip(1_000_200 + number, SceneOptions(height=64, width=64, frames=6)), root / f"clip{number}")
        jobs.append(
            PredictionJob(
                clip / "left", clip / "right", root / f"out{number}", "bidastereo-compact",
                outputs=OutputOptions(formats=("npy", "png16")),
                existing="resume",  # a second run does only what is missing
                threads=1,  # as `predict --threads 1`: float sums split the same way (docs/distributed.md)
            )  # fmt: skip
        )
    if importlib.util.find_spec("ray") is not None:  # pip install "bidastereo[ray]"
        from bidastereo.apps.distributed import ClusterOptions, run_jobs, summary_table

        print(summary_table(run_jobs(jobs, ClusterOptions(num_cpus=2))))  # a local instance, loopback only
    else:
        for job in jobs:
            report = run_prediction(job)  # loads the model once per job; pass model= to share one
            print(f"{job.out}: {report.frames_written} frames, {report.files_written} files written")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp(prefix="bidastereo-many-")))

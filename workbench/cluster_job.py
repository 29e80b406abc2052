"""`guidedvla-workbench --ray ADDRESS`: the background analysis of every episode of the dataset on a Ray cluster,
as one job of the workbench's queue (listed on every page with its progress, cancellable).

The cluster fills the session (`probes.distributed.extract_on_ray`, one model per worker) with the records the
workbench reads (each model's `ModelHandle.spec`); an episode a client opens is then served from the session by
the usual path (`Workbench.ensure_records` consults `probes.extract.cached_episode` before it computes). What is
on screen is still analysed here, at once: the job never waits on it, nor it on the job. Cancelling the job sends
no further episode (those under way on the cluster are dropped; what landed stays in the session).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from probes.distributed import connect_if_pending, extract_on_ray

if TYPE_CHECKING:
    from workbench.state import Workbench
    from workbench.worker import Job


def analyse_on_cluster(
    wb: Workbench,
    address: str,
    *,
    tokenizer: str | None = None,
    device: str | None = "auto",
    threads: int = 1,
) -> Job:
    """Submit the job that extracts, on the Ray cluster at `address`, every episode the session lacks for each
    loaded model (`tokenizer`, `device`, `threads`: as `extract_on_ray`); returns the job."""

    def run(job: Job) -> None:
        inputs = [(h.model, h.frames, h.spec) for h in wb.models]
        with connect_if_pending(address, inputs, wb.session):
            for handle in wb.models:

                def progress(done: int, total: int, detail: str, name: str = handle.name) -> None:
                    job.progress(done, total, f"{name}: {detail}")

                extract_on_ray(
                    address,
                    handle.model,
                    handle.frames,
                    wb.session,
                    handle.spec,
                    tokenizer=tokenizer,
                    device=device,
                    threads=threads,
                    on_progress=progress,
                )
        for e in {ui.view.episode for ui in wb.views()}:  # an episode on screen shows what landed at once
            wb.ensure_records(e)

    return wb.submit(f"analyse {len(wb.episodes)} episodes on Ray {address}", run, key="ray")

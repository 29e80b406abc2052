"""Extraction on a Ray cluster (`probes.distributed`, `--ray ADDRESS`): records bit for bit the local ones, only
the episodes the session lacks are sent, the report and the workbench's background job fill the one session,
cancelling stops sending, and a bad address is one sentence. One local 2-CPU cluster serves the whole module
(`--ray local` joins a cluster this process started)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from guidedvla.data.open import open_dataset
from probes.cli import probe_main
from probes.distributed import extract_on_ray
from probes.extract import (
    EpisodeRecord,
    ExtractSpec,
    cached_episode,
    extract_episode,
    load_model,
    open_frames,
)
from sessions import Session
from tests.e2e import builders

ray = pytest.importorskip("ray")
EPISODES = 3
SWAPPED = "front=observation.images.wrist,wrist=observation.images.front"  # not the inferred mapping


@pytest.fixture(scope="module")
def cluster():
    torch.set_num_threads(1)  # as the actors run (threads=1 unless a test says otherwise)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def setup(tmp_path_factory, cluster):
    root = tmp_path_factory.mktemp("distributed")
    guided, _ = builders.checkpoints(root / "ckpt")
    data = builders.synthetic_dataset(root / "data", episodes=EPISODES)
    return root, guided, data


def entries(session: Session) -> dict:
    """The session's episode records on disk, with their modification times."""
    return {p.name: p.stat().st_mtime_ns for p in (session.root / "cache").rglob("*.safetensors")}


def assert_same(a: EpisodeRecord, b: EpisodeRecord) -> None:
    for field in dataclasses.fields(EpisodeRecord):
        x, y = getattr(a, field.name), getattr(b, field.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), field.name
        else:
            assert x == y, field.name


def test_report_on_ray_stores_the_local_records_bit_for_bit_and_sends_only_what_is_missing(setup, capsys):
    root, ckpt, data = setup
    spec = ExtractSpec(steps="first", batch_size=16)  # what the report's arguments below extract
    here = Session.open(root / "local", create=True)
    model = load_model(here, ckpt)
    frames = open_frames(open_dataset(data, SWAPPED), model)  # the workers must open it with this mapping too
    local = [extract_episode(model, frames, e, here, spec) for e in range(EPISODES)]

    session = Session.open(root / "session", create=True)
    extract_episode(model, frames, 1, session, spec)  # the session has episode 1 already
    out = root / "report"
    argv = ["report", "--ckpt", str(ckpt), "--data", str(data), "--cameras", SWAPPED, "--out", str(out)]
    argv += ["--session", str(session.root), "--capture-steps", "first", "--device", "cpu", "--quiet"]
    argv += ["--headscan", "off", "--attribution", "off", "--sae-place", "off"]  # the records alone, counted below
    assert probe_main([*argv, "--ray", "local"]) == 0
    assert "2 episodes extracted on the Ray cluster local" in capsys.readouterr().out
    assert json.loads((out / "results.json").read_text())["models"]["A"]["grounding"]["object"]["mass"] > 0
    on_disk = entries(session)
    # the report computed nothing itself: had the workers stored under another key, it would have added its own
    assert len(on_disk) == EPISODES
    for e in range(EPISODES):
        assert_same(cached_episode(model, frames, e, session, spec), local[e])
    # everything cached: nothing is sent, no cluster is even reached (this address has none)
    assert extract_on_ray("127.0.0.1:1", model, frames, session, spec) == []
    assert entries(session) == on_disk


def test_workbench_job_fills_the_session_the_analysis_serves_from_it_and_a_cancel_sends_no_more(setup):
    from workbench.cluster_job import analyse_on_cluster

    root, ckpt, data = setup
    wb = builders.open_workbench(data, [ckpt], root / "wb")
    try:
        assert wb.wait_idle(60) and wb.record_complete(0, 0)  # episode 0, analysed here as it opens
        handle = wb.models[0]
        changed = wb.jobs.on_change

        def cancel_at_first(job) -> None:  # the user presses Cancel once the first episode has landed
            changed(job)
            if job.done == 1:
                wb.jobs.cancel(job.id)

        wb.jobs.on_change = cancel_at_first
        # threads=2 on the 2-CPU cluster: one worker, so episodes 1 and 2 are sent one after the other
        job = analyse_on_cluster(wb, "local", threads=2)
        assert wb.wait_idle(180) and job.state == "cancelled", job.describe()
        assert (job.done, job.total) == (1, 2)
        stored = [cached_episode(handle.model, handle.frames, e, wb.session, handle.spec) for e in (1, 2)]
        assert stored[0] is not None and stored[1] is None  # episode 2 was never sent
        # every denoising step and the sampled actions too, bit for bit (this one on 2 torch threads)
        here = Session.open(root / "wb-local", create=True)
        assert_same(stored[0], extract_episode(handle.model, handle.frames, 1, here, handle.spec))
        assert not wb.record_complete(0, 1)
        wb.ensure_records(1)  # what opening episode 1 does: read from the session at once, nothing queued
        assert wb.record_complete(0, 1)
    finally:
        wb.close()
        wb.server.stop()


@pytest.mark.parametrize(
    ("address", "said"),
    [("127.0.0.1:1", "--ray 127.0.0.1:1: no Ray cluster answers there"), ("cluster", "is not a Ray address")],
)
def test_a_bad_address_is_one_sentence(setup, capsys, address, said):
    from workbench import app

    root, ckpt, data = setup
    inputs = ["--ckpt", str(ckpt), "--data", str(data), "--session", str(root / "bad")]
    for command in (
        lambda: probe_main(["extract", *inputs, "--quiet", "--ray", address]),
        lambda: app.main([*inputs, "--port", "0", "--ray", address]),
    ):  # said before anything loads
        assert command() == 2
        err = capsys.readouterr().err
        assert said in err and err.count("\n") == 1, err

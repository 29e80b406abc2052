"""sessions/: atomic writes, content keys, corrupt entries, sweep cells, gc and the CLI, on real files."""

from __future__ import annotations

import hashlib
import json
import logging
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

import sessions.keys
from guidedvla.atomic import is_temp_file
from guidedvla.cli import main as guidedvla_main
from guidedvla.errors import UserError
from sessions import (
    NonFiniteRecordError,
    Session,
    atomic_path,
    atomic_write_json,
    atomic_write_text,
    load_tensors,
    save_tensors,
)
from tests.fixture_paths import REPO


def make_checkpoint(path: Path, seed: int = 0) -> Path:
    gen = torch.Generator().manual_seed(seed)
    save_tensors(path, {"w": torch.randn(8, 8, generator=gen)}, {"config": "{}"})
    return path


def make_dataset(root: Path, episodes: int = 2) -> Path:
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
    (root / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v3.0", "fps": 10}))
    table = pa.table({"episode_index": list(range(episodes)), "length": [50] * episodes})
    pq.write_table(table, root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    return root


@pytest.fixture
def setup(tmp_path):
    """A session with a checkpoint and a dataset bound: (session, key parts, checkpoint path, data root)."""
    ckpt = make_checkpoint(tmp_path / "model.safetensors")
    data = make_dataset(tmp_path / "data")
    session = Session.open(tmp_path / "session", create=True)
    key = {
        "checkpoint": session.bind_checkpoint(ckpt),
        "dataset": session.bind_dataset(data),
        "episode": 1,
        "frame": 7,
        "capture": {"layers": [12, 13], "heads": "object"},
    }
    return session, key, ckpt, data


class Counter:
    """A compute function that counts its calls."""

    def __init__(self, value: float = 1.0):
        self.calls = 0
        self.value = value

    def __call__(self):
        self.calls += 1
        return {"probs": torch.full((2, 3), self.value), "mask": np.ones(4, dtype=bool)}, {"step": "t=1"}


# ---- atomic writes -----------------------------------------------------------------------------------------


def test_failed_rename_leaves_old_file_intact_and_no_temp_file(tmp_path, monkeypatch):
    target = atomic_write_text(tmp_path / "results.json", '{"old": 1}')

    def crash(src, dst):
        raise OSError("simulated crash during rename")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError, match="simulated crash"):
        atomic_write_json(target, {"new": 2})
    with pytest.raises(OSError), atomic_path(target) as tmp:
        tmp.write_text("half")
    assert json.loads(target.read_text()) == {"old": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]


def test_temp_file_of_a_killed_writer_is_never_an_entry_and_gc_removes_it(setup):
    session, key, _, _ = setup
    entry = session.cache("attention", key)
    entry.save({"probs": torch.ones(3)})
    # a real crash: the writer process dies between writing its temp file and the rename
    script = f"""
        from guidedvla.atomic import atomic_path
        import os
        with atomic_path({str(entry.path)!r}) as tmp:
            tmp.write_bytes(b"garbage, half written")
            os._exit(9)
    """
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(script)], cwd=REPO)
    assert proc.returncode == 9
    temps = [p for p in entry.path.parent.iterdir() if is_temp_file(p)]
    assert len(temps) == 1
    assert [i.path for i in session.list_entries()] == [entry.path]
    assert torch.equal(entry.load().tensors["probs"], torch.ones(3))
    removed = session.gc()
    assert [(r.path, r.kind) for r in removed] == [(temps[0], "temp")]
    assert not temps[0].exists() and entry.exists()


def test_tensors_round_trip_with_their_types(tmp_path):
    base = torch.arange(20, dtype=torch.float32).reshape(4, 5)
    tensors = {
        "view": base[:, 1:3],  # a non-contiguous view of a larger buffer
        "same": base,
        "bf16": torch.ones(3, dtype=torch.bfloat16),
        "np": np.arange(6, dtype=np.int16).reshape(2, 3),
        "flags": np.array([True, False]),
    }
    path = save_tensors(tmp_path / "r.safetensors", tensors, {"note": "x"})
    loaded, meta = load_tensors(path)
    assert meta["note"] == "x"
    assert torch.equal(loaded["view"], base[:, 1:3]) and torch.equal(loaded["same"], base)
    assert loaded["bf16"].dtype == torch.bfloat16
    assert isinstance(loaded["np"], np.ndarray) and loaded["np"].dtype == np.int16
    np.testing.assert_array_equal(loaded["flags"], [True, False])


# ---- cache keys --------------------------------------------------------------------------------------------


def test_reopening_never_recomputes_a_valid_entry(setup):
    session, key, _, _ = setup
    compute = Counter()
    first = session.get_or_compute("attention", key, compute)
    assert compute.calls == 1 and first.meta == {"step": "t=1"}
    for _ in range(3):
        reopened = Session.open(session.root)
        record = reopened.get_or_compute("attention", dict(key), compute)
    assert compute.calls == 1
    assert torch.equal(record.tensors["probs"], torch.full((2, 3), 1.0))
    assert isinstance(record.tensors["mask"], np.ndarray)
    assert record.meta == {"step": "t=1"}


def test_changed_checkpoint_bytes_are_a_cache_miss(setup):
    session, key, ckpt, _ = setup
    session.get_or_compute("attention", key, Counter(1.0))
    make_checkpoint(ckpt, seed=1)  # retrained in place: same path, other bytes
    key2 = key | {"checkpoint": session.bind_checkpoint(ckpt)}
    assert key2["checkpoint"] != key["checkpoint"]
    assert key2["checkpoint"] == hashlib.sha256(ckpt.read_bytes()).hexdigest()
    compute = Counter(2.0)
    record = session.get_or_compute("attention", key2, compute)
    assert compute.calls == 1 and record.tensors["probs"][0, 0] == 2.0
    # the old checkpoint is no longer bound, so its entries cannot even be asked for
    with pytest.raises(ValueError, match="not bound"):
        session.cache("attention", key)


def test_changed_dataset_meta_is_a_cache_miss(setup):
    session, key, _, data = setup
    session.get_or_compute("attention", key, Counter())
    make_dataset(data, episodes=3)
    key2 = key | {"dataset": session.bind_dataset(data)}
    assert key2["dataset"] != key["dataset"]
    compute = Counter()
    session.get_or_compute("attention", key2, compute)
    assert compute.calls == 1


def test_schema_bump_and_package_version_are_cache_misses(setup, monkeypatch):
    session, key, _, _ = setup
    session.get_or_compute("attention", key, Counter(), schema=1)
    compute = Counter()
    session.get_or_compute("attention", key, compute, schema=2)
    assert compute.calls == 1
    monkeypatch.setattr(sessions.keys, "package_version", lambda: "99.0.0")
    session.get_or_compute("attention", key, compute, schema=2)
    assert compute.calls == 2


def test_key_parts_are_content_ids_not_paths(setup, tmp_path):
    session, key, ckpt, _ = setup
    with pytest.raises(TypeError, match="is a path"):
        session.cache("attention", key | {"checkpoint": ckpt})
    with pytest.raises(ValueError, match="not bound"):
        session.cache("attention", key | {"checkpoint": "0" * 64})
    # order of keys and dataclass-vs-dict spelling do not change the key
    reordered = dict(reversed(list(key.items())))
    assert session.cache("attention", reordered).key == session.cache("attention", key).key
    assert list(session.manifest["captures"].values()) == [{"heads": "object", "layers": [12, 13]}]


def test_checkpoint_is_hashed_once_while_size_and_mtime_hold(setup, monkeypatch):
    session, _, ckpt, _ = setup
    calls = []
    real = hashlib.file_digest
    monkeypatch.setattr(hashlib, "file_digest", lambda f, name: calls.append(name) or real(f, name))
    first = Session.open(session.root).bind_checkpoint(ckpt)
    assert calls == []
    make_checkpoint(ckpt, seed=5)
    second = Session.open(session.root).bind_checkpoint(ckpt)
    assert len(calls) == 1 and second != first


def test_dataset_without_info_json_is_a_user_error(tmp_path):
    session = Session.open(tmp_path / "s", create=True)
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match=r"has no meta/info.json"):
        session.bind_dataset(tmp_path / "empty")


# ---- bad records -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("damage", ["truncate", "bad_header", "empty"])
def test_corrupt_entry_is_recomputed_with_one_log_line(setup, caplog, damage):
    session, key, _, _ = setup
    entry = session.cache("attention", key)
    entry.save({"probs": torch.ones(64)})
    data = entry.path.read_bytes()
    damaged = {"truncate": data[:-10], "bad_header": b"\xff" * 8 + data[8:], "empty": b""}[damage]
    entry.path.write_bytes(damaged)
    assert not entry.exists()
    compute = Counter()
    with caplog.at_level(logging.WARNING, logger="sessions"):
        record = session.get_or_compute("attention", key, compute)
    assert compute.calls == 1 and record.tensors["probs"].shape == (2, 3)
    assert len(caplog.records) == 1 and "corrupt cache entry attention/" in caplog.records[0].getMessage()
    assert entry.exists() and entry.load().tensors["probs"].shape == (2, 3)


def test_nan_record_is_refused_naming_the_entry(setup):
    session, key, _, _ = setup
    entry = session.cache("attention", key)
    with pytest.raises(
        NonFiniteRecordError, match=r"attention/[0-9a-f]{12} \(episode=1, frame=7\) has 1 NaN.*'probs'"
    ):
        entry.save({"probs": torch.tensor([0.5, float("nan")])})
    with pytest.raises(NonFiniteRecordError):
        entry.save({"probs": np.array([np.nan])})
    assert not entry.path.exists()


# ---- gc ----------------------------------------------------------------------------------------------------


def test_gc_removes_stale_and_corrupt_entries_and_keeps_valid_ones(setup, monkeypatch):
    session, key, ckpt, data = setup
    old_ckpt = session.cache("attention", key)
    old_ckpt.save({"probs": torch.ones(2)})
    corrupt = session.cache("attention", key | {"frame": 8})
    corrupt.save({"probs": torch.ones(2)})
    corrupt.path.write_bytes(corrupt.path.read_bytes()[:20])
    other_schema = session.cache("features", key, schema=1)
    other_schema.save({"pooled": torch.ones(2)})
    make_checkpoint(ckpt, seed=3)
    new_key = key | {"checkpoint": session.bind_checkpoint(ckpt)}
    session.cache("features", new_key, schema=2)  # the probe bumped its schema
    valid = session.cache("attention", new_key)
    valid.save({"probs": torch.zeros(2)})

    statuses = {i.path: session.entry_status(i) for i in session.list_entries()}
    assert statuses[valid.path] == "valid"
    assert statuses[old_ckpt.path].startswith("stale: checkpoint")
    assert statuses[corrupt.path].startswith("corrupt")
    assert statuses[other_schema.path].startswith("stale: made by code")

    planned = session.gc(dry_run=True)
    assert len(planned) == 3 and old_ckpt.path.exists()
    removed = session.gc()
    assert {r.path for r in removed} == {old_ckpt.path, corrupt.path, other_schema.path}
    assert [i.path for i in session.list_entries()] == [valid.path]
    assert not (session.root / "cache" / "features").exists()
    assert session.gc() == []


# ---- sweep cells -------------------------------------------------------------------------------------------


def test_cell_runs_once_and_a_done_cell_is_never_claimed_again(setup):
    session, key, _, _ = setup
    cell = session.cell("object", {"alpha": 0.5, "checkpoint": key["checkpoint"]})
    assert cell.status == "pending"
    assert cell.claim() and cell.status == "running" and not cell.interrupted
    assert not cell.claim()  # this process is alive and running it
    cell.finish({"success": 0.8, "object_mass": np.float32(0.75)})
    again = Session.open(session.root).cell("object", {"checkpoint": key["checkpoint"], "alpha": 0.5})
    assert again.status == "done" and again.result == {"success": 0.8, "object_mass": 0.75}
    assert not again.claim()
    with pytest.raises(RuntimeError, match="claim"):
        again.finish({"success": 0.0})


def test_interrupted_cell_is_rerun_and_failed_cell_retried(setup):
    session, _, _, _ = setup
    script = f"""
        import os
        from sessions import Session
        cell = Session.open({str(session.root)!r}).cell("depth", {{"delta": 0.25}})
        assert cell.claim()
        os._exit(0)  # killed mid-cell
    """
    subprocess.run([sys.executable, "-c", textwrap.dedent(script)], cwd=REPO, check=True)
    cell = session.cell("depth", {"delta": 0.25})
    assert cell.status == "running" and cell.interrupted
    assert cell.claim() and cell.state()["attempts"] == 2
    cell.fail("rollout diverged")
    assert cell.status == "failed" and not cell.claim(retry_failed=False)
    assert cell.claim()
    cell.finish({"success": 0.4})
    assert [c.status for c in session.cells("depth")] == ["done"]


# ---- concurrency -------------------------------------------------------------------------------------------


def test_two_processes_writing_one_session_both_survive(tmp_path):
    worker = """
        import sys
        import numpy as np
        from sessions import Session
        root, name = sys.argv[1], sys.argv[2]
        ckpt = root + "-" + name + ".bin"
        open(ckpt, "wb").write(name.encode() * 1000)
        session = Session.open(root, create=True)
        cid = session.bind_checkpoint(ckpt, name=name)
        for frame in range(25):
            key = {"checkpoint": cid, "frame": frame, "capture": {"who": name}}
            session.cache("features", key).save({"x": np.full(16, frame, dtype=np.float32)})
        for level in range(8):
            cell = session.cell("skill", {"gamma": level})
            if cell.claim():
                cell.finish({"by": name})
    """
    root = tmp_path / "shared"
    procs = [
        subprocess.Popen([sys.executable, "-c", textwrap.dedent(worker), str(root), name], cwd=REPO)
        for name in ("a", "b")
    ]
    assert [p.wait(timeout=60) for p in procs] == [0, 0]
    session = Session.open(root)
    assert set(session.manifest["checkpoints"]) == {"a", "b"}
    assert len(session.manifest["captures"]) == 2
    entries = session.list_entries("features")
    assert len(entries) == 50 and all(session.entry_status(i) == "valid" for i in entries)
    cells = session.cells("skill")
    assert len(cells) == 8 and all(c.status == "done" and c.state()["attempts"] == 1 for c in cells)


# ---- results and the CLI -----------------------------------------------------------------------------------


def test_results_figures_and_recordings_live_in_their_folders(setup):
    session, _, _, _ = setup
    json_path = session.write_result("grounding", {"object_mass": np.float64(0.71), "heads": [0, 1]})
    table_path = session.write_result("per_head.parquet", {"head": [0, 1], "mass": [0.7, 0.2]})
    assert json_path == session.root / "results" / "grounding.json"
    assert session.read_result("grounding") == {"object_mass": 0.71, "heads": [0, 1]}
    assert session.read_result("per_head.parquet").column("mass").to_pylist() == [0.7, 0.2]
    assert table_path.suffix == ".parquet"
    assert session.figure_path("keyframes") == session.root / "figures" / "keyframes.png"
    assert session.recording_path("episode_3") == session.root / "recordings" / "episode_3.rrd"
    with pytest.raises(ValueError, match="relative path"):
        session.results_path("../escape.json")
    with pytest.raises(ValueError, match="NaN"):
        session.write_result("bad", {"m": float("nan")})
    assert not (session.root / "results" / "bad.json").exists()


def test_cli_list_show_and_gc(setup, capsys):
    session, key, ckpt, _ = setup
    session.cache("attention", key).save({"probs": torch.ones(4)})
    stale = session.cache("attention", key | {"frame": 1})
    stale.save({"probs": torch.ones(4)})
    session.cell("object", {"alpha": 1.0})
    session.write_result("grounding", {"m": 1.0})
    make_checkpoint(ckpt, seed=9)
    new_key = key | {"checkpoint": session.bind_checkpoint(ckpt)}
    session.cache("attention", new_key).save({"probs": torch.ones(4)})

    assert guidedvla_main(["sessions", "list", str(session.root.parent)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].split() == ["SESSION", "CHECKPOINTS", "DATASET", "ENTRIES", "SIZE", "MODIFIED"]
    assert len(out) == 2 and out[1].startswith(str(session.root))
    assert f"model.safetensors@{new_key['checkpoint'][:12]}" in out[1] and "  3  " in out[1]

    assert guidedvla_main(["sessions", "show", str(session.root)]) == 0
    out = capsys.readouterr().out
    assert "attention" in out and "1 valid, 2 stale, 0 corrupt" in out
    assert "1 pending" in out and "grounding.json" in out

    assert guidedvla_main(["sessions", "gc", str(session.root), "--dry-run"]) == 0
    assert "would remove 2 stale entries in attention" in capsys.readouterr().out
    assert len(session.list_entries()) == 3
    assert guidedvla_main(["sessions", "gc", str(session.root)]) == 0
    assert "removed 2 stale entries" in capsys.readouterr().out
    assert len(session.list_entries()) == 1


def test_cli_names_a_folder_that_is_not_a_session(tmp_path, capsys):
    assert guidedvla_main(["sessions", "show", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "no manifest.json" in err and "\n" not in err
    assert guidedvla_main(["sessions", "gc", str(tmp_path / "missing")]) == 2
    assert "is not a folder" in capsys.readouterr().err


def test_a_file_copied_under_another_key_is_not_served(setup):
    session, key, _, _ = setup
    source = session.cache("attention", key)
    source.save({"probs": torch.ones(2)})
    other = session.cache("attention", key | {"frame": 99})
    other.path.write_bytes(source.path.read_bytes())
    assert not other.exists() and other.load() is None
    (info,) = [i for i in session.list_entries() if i.path == other.path]
    assert session.entry_status(info) == "corrupt: its metadata does not match its file name"

"""What a user waits for in the workbench: the first overlay.

pi0 part: the `pi0` preset (3.5B parameters) with random weights written as a real checkpoint (our safetensors
format, a word tokenizer in its extras; ~14 GB float32), over a one-episode dataset in the LIBERO layout (two
cameras at the synthetic 56 px, resized to the model's 224 px by the checkpoint's processor, the third camera
slot padded as pi0 does). `guidedvla-workbench --ckpt ... --data ...` runs as a subprocess exactly as a user
starts it (torch's default threads: both cores); a browserless page (tests/workbench/pages.Page) connects as
soon as the app prints its URL and the clock stops when that page receives a frame line saying its frame has an
overlay. Peak memory is the child's VmHWM (/proc). Then, in this process with 2 threads: this machine's float32
matmul rate (a 4096^2 matmul, 2 n^3 FLOPs) and one `sample_actions` at batch 1 of the same checkpoint, its FLOPs
counted by torch's FlopCounterMode over the timed call, as a fraction of that rate.

tiny part (demo:guidedvla on demo:data, 1 thread: the machine is shared): the time to the first overlay of a
frame in the middle of an episode and the analysis throughput, in the workbench with a page that jumps there,
on-screen-first vs the same workbench analysing the whole episode in frame order (the previous workbench's
order: frames 0-1, then batches of 8), and `extract_episode` alone (no page, no renders) for the workbench's own
overhead; all in one run, medians of rotating repeats.

    .venv/bin/python benchmarks/bench_first_overlay.py [--skip-pi0] [--skip-tiny] [--workdir /tmp/bench_pi0]
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
from _timing import matmul_gflops  # noqa: E402

TARGET_S, TARGET_GB = 90.0, 16.0
NEED_GB = 17.0  # free memory the pi0 part needs (14 GB of weights, activations, the app)
FRAME_LINE = " shown · overlay:"  # the status frame line once the frame on screen has its overlay


def random_pi0(cfg):
    """The pi0 preset with N(0, 0.02) weights (norms 0), built on the meta device and materialised in place; the
    expert's unused lm_head is dropped (the loader fills it with zeros, never touched)."""
    from guidedvla.model import Pi0Model

    with torch.device("meta"):
        model = Pi0Model(cfg)
    model.paligemma_with_expert.gemma_expert.lm_head = torch.nn.Identity()
    gen = torch.Generator().manual_seed(0)
    for name, module in model.named_modules():
        for pname, p in list(module.named_parameters(recurse=False)):
            real = torch.empty(p.shape, dtype=p.dtype)
            real.zero_() if "norm" in name else real.normal_(0.0, 0.02, generator=gen)
            setattr(module, pname, torch.nn.Parameter(real, requires_grad=False))
    pali = model.paligemma_with_expert.paligemma
    pali.lm_head.weight = pali.model.language_model.embed_tokens.weight  # the tie
    return model.eval()


def write_inputs(workdir: Path) -> tuple[Path, Path]:
    """(checkpoint, dataset) under `workdir`, written once (the checkpoint by a child process, so its memory is
    returned before the app starts)."""
    from tests.e2e.builders import synthetic_dataset

    data = workdir / "data"
    if not data.exists():
        synthetic_dataset(data, episodes=1, length=12, libero=True)
    ckpt = workdir / "pi0.safetensors"
    if not ckpt.exists():
        t0 = time.perf_counter()
        subprocess.run([sys.executable, __file__, "--write-checkpoint", str(ckpt), str(data)], check=True)
        print(f"wrote {ckpt} ({ckpt.stat().st_size / 1e9:.1f} GB) in {time.perf_counter() - t0:.0f} s")
    return ckpt, data


def write_checkpoint(ckpt: Path, data: Path) -> None:
    from guidedvla.checkpoint import save_checkpoint
    from guidedvla.config import preset
    from guidedvla.data.lerobot import LeRobotV3Dataset
    from guidedvla.processor import TOKENIZER_KEY
    from guidedvla.tokenizer import WordTokenizer

    tasks = list(LeRobotV3Dataset(data).tasks)
    save_checkpoint(
        ckpt, random_pi0(preset("pi0")), {TOKENIZER_KEY: WordTokenizer.from_texts(tasks).to_json()}
    )


def child_peak_gb(pid: int) -> float:
    """VmHWM (peak resident set) of a running process."""
    text = Path(f"/proc/{pid}/status").read_text()
    return int(re.search(r"VmHWM:\s+(\d+) kB", text).group(1)) / 1024**2


def first_overlay_of_the_app(ckpt: Path, data: Path, workdir: Path) -> tuple[float, float, float]:
    """(seconds from launch to the app's URL, seconds from launch to the first overlay on a page, peak GB)."""
    from tests.e2e.browser import free_port
    from tests.workbench.pages import Page

    port = free_port()
    session = workdir / "session"
    shutil.rmtree(session, ignore_errors=True)
    app = ROOT / ".venv" / "bin" / "guidedvla-workbench"
    command = [
        str(app),
        "--ckpt",
        str(ckpt),
        "--data",
        str(data),
        "--session",
        str(session),
        "--port",
        str(port),
    ]
    print("$", " ".join(command), flush=True)
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}  # as a user runs it: every core
    t0 = time.perf_counter()
    child = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    ready = threading.Event()
    ready_s = [float("nan")]

    def read() -> None:
        for line in child.stdout:
            print("  app:", line.rstrip(), flush=True)
            if "GuidedVLA Workbench: http" in line:
                ready_s[0] = time.perf_counter() - t0
                ready.set()

    threading.Thread(target=read, daemon=True).start()
    peak, page = 0.0, None
    try:
        while not ready.wait(1.0):
            if child.poll() is not None:
                raise SystemExit(f"the app exited with {child.returncode} before it was ready")
            peak = max(peak, child_peak_gb(child.pid))
        page = Page(port)
        while True:
            said = [str(m) for m in page.messages[-200:] if "Gui" in m.get("type", "")]
            if any(FRAME_LINE in m for m in said):
                overlay_s = time.perf_counter() - t0
                break
            if child.poll() is not None:
                raise SystemExit(f"the app exited with {child.returncode} before the first overlay")
            peak = max(peak, child_peak_gb(child.pid))
            time.sleep(0.2)
        peak = max(peak, child_peak_gb(child.pid))
    finally:
        if page is not None:
            page.close()
        child.terminate()
        child.wait(30)
    return ready_s[0], overlay_s, peak


def sample_actions_rate(ckpt: Path, data: Path) -> tuple[float, float]:
    """(seconds, GFLOPs) of one `sample_actions` at batch 1 on the dataset's first frame, through the workbench's
    own loading path; FLOPs counted by torch over the timed call."""
    from torch.utils.flop_counter import FlopCounterMode

    from probes import extract

    model = extract.load_model(None, ckpt)
    frames = extract.open_frames(data, model)
    obs = extract.collate(frames, [0]).observation
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        t0 = time.perf_counter()
        model.sample_actions(obs, noise=extract.batch_noise(model, 0, 0, [0]))
        seconds = time.perf_counter() - t0
    return seconds, counter.get_total_flops() / 1e9


def pi0_part(workdir: Path) -> None:
    available = psutil.virtual_memory().available / 1024**3
    workdir.mkdir(parents=True, exist_ok=True)
    free_disk = shutil.disk_usage(workdir).free / 1024**3
    print(f"pi0 preset: {available:.1f} GB memory available, {free_disk:.0f} GB free disk in {workdir}")
    if available < NEED_GB:
        print(f"WARNING: the pi0 part needs {NEED_GB:.0f} GB of free memory; skipped (other processes run)")
        return
    if free_disk < 16 and not (workdir / "pi0.safetensors").exists():
        print("WARNING: the pi0 checkpoint needs 15 GB of disk; skipped")
        return
    ckpt, data = write_inputs(workdir)
    ready_s, overlay_s, peak = first_overlay_of_the_app(ckpt, data, workdir)
    print(f"app ready (URL printed) {ready_s:.1f} s after launch")
    print(
        f"first overlay {overlay_s:.1f} s after launch (target {TARGET_S:.0f} s): "
        f"{'met' if overlay_s <= TARGET_S else 'MISSED'}"
    )
    print(
        f"app peak RSS {peak:.2f} GB (target {TARGET_GB:.0f} GB): {'met' if peak <= TARGET_GB else 'MISSED'}"
    )
    torch.set_num_threads(2)  # the machine's two cores, as the app had them
    rate = matmul_gflops()
    print(f"float32 matmul 4096^2, 2 threads: {rate:.1f} GFLOP/s")
    seconds, gflop = sample_actions_rate(ckpt, data)
    print(
        f"sample_actions batch 1 (10 steps, 2 of 3 cameras): {seconds:.1f} s, {gflop / 1e3:.2f} TFLOP counted, "
        f"{gflop / seconds:.1f} GFLOP/s = {gflop / seconds / rate:.2f} of the matmul rate"
    )


SCREEN, IN_ORDER, ALONE = "on screen first", "in order from frame 0", "extract_episode alone"


def workbench_side(data: Path, ckpt: Path, session: Path, e: int, order: str) -> tuple[float, float]:
    """The workbench with one page: the page jumps to the middle frame of episode e; (seconds to that frame's
    overlay, frames/s of the whole episode's analysis). IN_ORDER: the same workbench analysing in frame order
    (the previous workbench's order), so both sides carry the same page renders."""
    from probes import extract
    from tests.e2e.builders import open_workbench

    wb = open_workbench(data, [ckpt], session)
    if order == IN_ORDER:
        wb._next_block = lambda buffer, e: extract.in_order(buffer)
    try:
        ui = wb.attach(wb.server)
        assert wb.wait_idle(300)  # episode 0, analysed as the page opened
        T = wb.episodes[e].length
        t0 = time.perf_counter()
        ui.go_to(e, T // 2)
        while not wb.analysed(0, e, T // 2):
            time.sleep(0.005)
        first = time.perf_counter() - t0
        while not wb.record_complete(0, e):
            time.sleep(0.005)
        return first, T / (time.perf_counter() - t0)
    finally:
        wb.close()
        wb.server.stop()


def extraction_alone(model, frames, spec, session: Path, e: int) -> tuple[float, float]:
    """Episode e in order by `extract_episode` with no workbench around it (frames 0-1, then batches of 8)."""
    from probes import extract
    from sessions import Session
    from workbench.state import FIRST_BATCH

    items = frames.episode_items(e)
    T, seen = items.stop - items.start, []
    t0 = time.perf_counter()

    def on_batch(done: int, total: int, partial) -> None:
        if done > T // 2 and not seen:
            seen.append(time.perf_counter() - t0)

    session = Session.open(session, create=True)
    extract.extract_episode(model, frames, e, session, spec, on_batch=on_batch, first_batch=FIRST_BATCH)
    return seen[0], T / (time.perf_counter() - t0)


def tiny_part(repeats: int) -> None:
    import tempfile

    from guidedvla.demo import resolve
    from probes import extract
    from workbench.analysis import ModelHandle

    torch.set_num_threads(1)  # the machine is shared; every side alike
    ckpt, data = resolve("demo:guidedvla"), resolve("demo:data")
    model = extract.load_model(None, ckpt)  # the one object the workbench loads too
    frames = extract.open_frames(data, model)
    spec = ModelHandle("m", ckpt, model, frames).spec  # the workbench's: every step of the guided layers
    e = 1
    sides: dict[str, list[tuple[float, float]]] = {SCREEN: [], IN_ORDER: [], ALONE: []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(repeats):
            order = list(sides)[r % 3 :] + list(sides)[: r % 3]  # rotate which side runs first
            for side in order:
                session = Path(tmp) / f"{len(sides[side])}-{side.replace(' ', '-')}"
                if side == ALONE:
                    result = extraction_alone(model, frames, spec, session, e)
                else:
                    result = workbench_side(data, ckpt, session, e, side)
                sides[side].append(result)
                print(f"  {side}: middle frame's overlay after {result[0]:.2f} s, {result[1]:.1f} frames/s")
    T = frames.episode_items(e).stop - frames.episode_items(e).start
    med = {
        k: (statistics.median(f for f, _ in v), statistics.median(r for _, r in v)) for k, v in sides.items()
    }
    for side, (first, fps) in med.items():
        print(
            f"tiny model, episode {e} ({T} frames), {side}: overlay of frame {T // 2} after {first:.2f} s, "
            f"{fps:.1f} frames/s (median of {repeats})"
        )
    (a_first, a_fps), (b_first, b_fps) = med[SCREEN], med[IN_ORDER]
    print(
        f"workbench, on screen first vs in order: middle frame's overlay {b_first / a_first:.2f}x sooner, "
        f"throughput x{a_fps / b_fps:.2f}; the workbench (renders per block) vs extraction alone: "
        f"throughput x{a_fps / med[ALONE][1]:.2f}"
    )


def main() -> None:
    if len(sys.argv) == 4 and sys.argv[1] == "--write-checkpoint":
        write_checkpoint(Path(sys.argv[2]), Path(sys.argv[3]))
        return
    parser = argparse.ArgumentParser()
    parser.add_argument("--skip-pi0", action="store_true")
    parser.add_argument("--skip-tiny", action="store_true")
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/bench_pi0"))
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    if not args.skip_tiny:
        tiny_part(args.repeats)
    if not args.skip_pi0:
        pi0_part(args.workdir)


if __name__ == "__main__":
    main()

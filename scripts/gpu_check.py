"""One prepared check of `--device` / `--dtype` on a GPU, written to run unseen (`bash scripts/gpu_check.sh`).

Every check runs the same inputs (the same CPU-drawn noise) on the CPU in float32 and on the device in float32
and bfloat16, and prints the max abs difference of every output to the CPU float32 result, relative to that
output's scale (max(1, max |cpu float32|)), with the times; the last lines are one PASS / FAIL per check:

  parity   the reference fixtures (../shared/fixtures or $GUIDEDVLA_FIXTURES: pi0_reference, pi05_reference,
           guidedvla_official_a) through `guidedvla.reference` (training forward, sampling, attention, losses);
  capture  `sample_actions` of demo:guidedvla on demo:data frames with every head, head outputs and the skill
           logits recorded at every step (records must come back float32 on the CPU);
  what-if  the workbench's what-if (`probes.extract.sample`) under a mass clamp, zeroed skill heads and a depth
           mix at once, in dataset action units;
  eval     `guidedvla eval` on one built-in suite task (1 episode): success and steps beside the CPU's;
  devices  `--device cuda:N` past the last GPU is one sentence (exit 2).

float32 runs with TF32 off (torch's matmul default; cuDNN's conv default is TF32 on), so float32 is float32.
DA3 depth runs in float32 in the parity check (its "official" precision autocasts, differently on CPU and GPU).
Exit 0 when every check passed, 1 otherwise, 2 without CUDA. `--device cpu` runs it all on the CPU (a dry run:
the float32 rows are 0 by construction, the bfloat16 rows are CPU bfloat16).
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import tempfile
import time
import traceback
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the checkout, installed or not

from guidedvla.devices import place_model  # noqa: E402

# max abs difference / max(1, max |cpu float32 value|) allowed per output. bfloat16: CPU bfloat16 runs reached
# 4.4e-2 (the official fixture's velocities) and 3.7e-2 (pi0.5 attention); a wrong cast or mask is O(1)
TOLERANCE = {"float32": 1e-4, "bfloat16": 1e-1}
FIXTURES = ("pi0_reference", "pi05_reference", "guidedvla_official_a")


def fixtures_dir() -> Path | None:
    from tests.fixture_paths import find_fixtures

    return find_fixtures()


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(device: torch.device, fn):
    sync(device)
    start = time.perf_counter()
    out = fn()
    sync(device)
    return out, time.perf_counter() - start


def flat(out) -> dict[str, torch.Tensor]:
    """Every tensor of a nested result (dict / list / Trace) by a dotted name, as float32 on the CPU."""
    if isinstance(out, torch.Tensor):
        return {"": out.detach().float().cpu()}
    if hasattr(out, "steps"):  # a Trace
        out = {f"step{k}": r.places for k, r in enumerate(out.steps)}
    items = out.items() if isinstance(out, dict) else enumerate(out)
    result = {}
    for key, value in items:
        for sub, tensor in flat(value).items():
            result[f"{key}.{sub}" if sub else str(key)] = tensor
    return result


def compare(name: str, dtype: str, base: dict, ours: dict, seconds: float, base_s: float) -> dict:
    """One row per check and dtype: the worst output's relative difference against the tolerance."""
    worst, worst_key, lines = 0.0, "-", []
    for key, ref in base.items():
        if key not in ours:
            raise RuntimeError(f"{name}: output {key} missing on the device")
        scale = max(1.0, float(ref.abs().max())) if ref.numel() else 1.0
        diff = float((ours[key] - ref).abs().max()) if ref.numel() else 0.0
        lines.append(f"    {key:<48} max abs diff {diff:.3e}  scale {scale:.3g}")
        if not diff / scale <= worst:  # NaN counts as the worst
            worst, worst_key = diff / scale, key
    tol = TOLERANCE[dtype]
    print(f"  {name} [{dtype}]: {len(base)} outputs, device {seconds:.2f} s vs cpu float32 {base_s:.2f} s")
    print("\n".join(lines))
    ok = worst <= tol
    return {
        "check": f"{name} {dtype}",
        "ok": ok,
        "line": f"worst relative diff {worst:.2e} ({worst_key}) vs tolerance {tol:g}; "
        f"{seconds:.2f} s (cpu float32 {base_s:.2f} s)",
    }


def across_dtypes(name: str, device: torch.device, model, run) -> list[dict]:
    """`run(model)` on the CPU in float32 (the baseline), then on `device` in float32 and bfloat16."""
    cpu = place_model(copy.deepcopy(model), "cpu", "float32")
    base, base_s = timed(torch.device("cpu"), lambda: flat(run(cpu)))
    rows = []
    for dtype in ("float32", "bfloat16"):
        moved = place_model(copy.deepcopy(model), device, dtype)
        ours, seconds = timed(device, lambda m=moved: flat(run(m)))
        rows.append(compare(name, dtype, base, ours, seconds, base_s))
        del moved
    return rows


def check_parity(device: torch.device) -> list[dict]:
    from guidedvla import reference

    root = fixtures_dir()
    if root is None:
        return [{"check": "parity", "ok": None, "line": "no fixtures (set GUIDEDVLA_FIXTURES); skipped"}]
    rows = []
    for name in FIXTURES:
        path = root / name
        if not path.exists():
            rows.append({"check": f"parity {name}", "ok": None, "line": f"{path} is missing; skipped"})
            continue
        if reference.is_official_fixture(path):
            model, inputs, outputs, _ = reference.load_official_fixture(path)
            if model.uses_da3:
                model.depth_module.precision = "float32"
            steps = outputs["v_sample_steps"].shape[0] if "v_sample_steps" in outputs else None

            def run(m, inputs=inputs, steps=steps):
                return reference.run_official(m, {k: v.to(m.device) for k, v in inputs.items()}, steps)
        else:
            model, io = reference.load_fixture(path)

            def run(m, io=io):
                return reference.run(m, {k: v.to(m.device) for k, v in io.items()})

        rows += across_dtypes(f"parity {name}", device, model, run)
    return rows


def demo_batch():
    from probes import extract

    model = extract.load_model(None, "demo:guidedvla")
    frames = extract.open_frames("demo:data", model)
    return model, frames, extract.collate(frames, range(8))


def check_capture(device: torch.device) -> list[dict]:
    from guidedvla.capture import Capture
    from probes import extract

    model, _, batch = demo_batch()
    noise = extract.batch_noise(model, 0, 0, batch.frame_index.tolist())
    capture = Capture(heads="all", head_outputs=True, steps="all")

    def run(m):
        actions, trace = m.sample_actions(batch.observation, noise=noise, capture=capture)
        tensors = [actions, *(v for r in trace.steps for f in r.places.values() for v in f.values())]
        wrong = {(str(t.dtype), str(t.device)) for t in tensors} - {("torch.float32", "cpu")}
        if wrong:
            raise RuntimeError(f"actions and records must come back float32 on the cpu, got {wrong}")
        return {"actions": actions, "trace": trace}

    return across_dtypes("capture", device, model, run)


def check_what_if(device: torch.device) -> list[dict]:
    from guidedvla.capture import ClampObjectMass, ScaleHeads
    from probes import extract

    model, frames, batch = demo_batch()
    stats = extract.depth_feature_stats(model, frames, [0], 64)
    maps = batch.targets.object_maps * batch.targets.object_valid[..., None]
    intervene = [
        ClampObjectMass(0.9, maps.float()),
        ScaleHeads("skill", 0.0),
        extract.depth_mix(0.5, 0, stats),
    ]
    frame_index = batch.frame_index.tolist()

    def run(m):
        return {"actions": torch.from_numpy(extract.sample(m, frames, 0, frame_index, intervene))}

    return across_dtypes("what-if", device, model, run)


def check_eval(device: torch.device, task: str) -> list[dict]:
    from guidedvla.cli import Parser, dispatch
    from guidedvla.commands import eval as eval_command

    def evaluate(where: str, dtype: str) -> tuple[dict, float]:
        parser = Parser(prog="guidedvla")
        eval_command.register(parser.add_subparsers(dest="command"))
        out = Path(tempfile.mkdtemp(prefix="gpu-check-eval-")) / "result.json"
        argv = ["eval", "--ckpt", "demo:guidedvla", "--tasks", task, "--episodes", "1", "--workers", "1"]
        argv += ["--out", str(out), "--device", where, "--dtype", dtype]
        torch.manual_seed(0)  # the policy's noise: the same draws in every run of this process
        start = time.perf_counter()
        code = dispatch(parser, argv)
        if code != 0:
            raise RuntimeError(f"guidedvla {' '.join(argv)} exited {code}")
        return json.loads(out.read_text()), time.perf_counter() - start

    base, base_s = evaluate("cpu", "float32")
    rows = []
    for dtype in ("float32", "bfloat16"):
        result, seconds = evaluate(str(device), dtype)
        ep, ref = result["episodes"][0], base["episodes"][0]
        line = (
            f"success {ep['success']} in {ep['steps']} steps vs cpu float32 {ref['success']} in {ref['steps']}; "
            f"{seconds:.1f} s (cpu float32 {base_s:.1f} s), policy {result['timing']['policy_s']:.1f} s"
        )
        print(f"  eval [{dtype}]: {line}")
        # closed loop: numerics may tip an episode either way, so the check is that it runs to the end
        rows.append({"check": f"eval {dtype}", "ok": len(result["episodes"]) == 1, "line": line})
    return rows


def check_device_index() -> list[dict]:
    from guidedvla.cli import Parser, dispatch
    from guidedvla.commands import inspect as inspect_command

    parser = Parser(prog="guidedvla")
    inspect_command.register(parser.add_subparsers(dest="command"))
    beyond = f"cuda:{torch.cuda.device_count()}" if torch.cuda.is_available() else "cuda"
    code = dispatch(parser, ["inspect", "--device", beyond])
    return [{"check": "devices", "ok": code == 2, "line": f"--device {beyond} exited {code} (want 2)"}]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda", help="the device to check (default cuda; cpu: a dry run)")
    p.add_argument("--task", default="push", help="the suite task of the eval check (default push)")
    p.add_argument(
        "--skip", default="", help="comma-separated checks to leave out: parity,capture,what-if,eval"
    )
    args = p.parse_args(argv)
    if args.device != "cpu" and not torch.cuda.is_available():
        print(
            f"gpu_check: no CUDA device is visible to torch {torch.__version__} (torch.cuda.is_available() is "
            "False); nothing was checked"
        )
        return 2
    device = torch.device(args.device)
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    os.environ.setdefault("MUJOCO_GL", "egl")
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    print(f"gpu_check on {device} ({name}), torch {torch.__version__}, tolerances {TOLERANCE}")
    checks = {
        "parity": lambda: check_parity(device),
        "capture": lambda: check_capture(device),
        "what-if": lambda: check_what_if(device),
        "eval": lambda: check_eval(device, args.task),
        "devices": check_device_index,
    }
    rows, started = [], time.perf_counter()
    for key, run in checks.items():
        if key in args.skip.split(","):
            continue
        print(f"== {key}", flush=True)
        try:
            rows += run()
        except Exception as err:  # one broken check must not hide the others' results
            traceback.print_exc()
            rows.append({"check": key, "ok": False, "line": f"raised {type(err).__name__}: {err}"})
    print(f"== summary ({time.perf_counter() - started:.0f} s)")
    for row in rows:
        verdict = {True: "PASS", False: "FAIL", None: "SKIP"}[row["ok"]]
        print(f"{verdict} {row['check']}: {row['line']}")
    return 1 if any(row["ok"] is False for row in rows) else 0


if __name__ == "__main__":
    sys.exit(main())

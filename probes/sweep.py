"""Factor-quality sweeps (paper Fig. factor_quality_analysis and appendix, factor-quality ablation): vary one
factor's strength, measure the factor quality the model actually reaches, and its closed-loop success.

- object: fine-tune with the clamped-mass loss to a target alpha (`GuidanceConfig(object_loss="clamped",
  object_alpha=alpha)`); quality = the object heads' measured mass inside the mask (and argmax-hit accuracy).
- skill: fine-tune with the soft-accuracy control loss to a target gamma (`skill_control_gamma=gamma`);
  quality = the skill head's measured soft accuracy on the labels (and the paper's linear probe on f-bar).
- depth: mix the depth features with matched noise, f~ = delta f + (1 - delta) eps (`MixDepth(delta)`), at
  inference only, or also while fine-tuning (fresh noise per batch, `FeatureNoise` as the model's
  `depth_noise`); the fine-tuned model is measured and rolled out with the same mixing. Quality = R^2 of a
  ridge probe reading the true depth of each depth-token cell from the depth heads' outputs (held-out
  episodes), beside the nominal delta, and as a control the same probe on as many heads that never read the
  depth tokens (`control_r2`).

Each (factor, level, mode) is a `sessions` cell (claim -> finish | fail) whose params hold everything the result
depends on, so a finished cell is never rerun and an interrupted one (its process died) is rerun from its last
saved stage: a fine-tuned model is saved into the session before it is measured and evaluated. Cells run in a
local process pool by default and as Ray tasks with `ray_address`; results are deterministic for their params.
"""

from __future__ import annotations

import concurrent.futures
import copy
import dataclasses
import multiprocessing
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from guidedvla.checkpoint import is_official_checkpoint, save_checkpoint
from guidedvla.config import GuidanceConfig
from guidedvla.errors import UserError
from guidedvla.model import Pi0Model
from guidedvla.model.depth import mix_with_noise
from guidedvla.noise import ROLLOUT_NOISE
from guidedvla.processor import saved_processor
from guidedvla.stats import paired
from probes.cluster import connect, user_error
from probes.extract import (
    ExtractSpec,
    depth_feature_stats,
    depth_mix,
    extract,
    load_model,
    missing_labels,
    model_extras,
    open_frames,
)
from probes.grounding import grounding, probe_layers
from probes.skill import linear_kl_probe, skill_features, skill_head, split_by_episode
from sessions import Session

FACTORS = ("object", "skill", "depth")
DEFAULT_LEVELS = {"object": (0.25, 0.5, 0.75, 1.0), "skill": (0.25, 0.5, 0.75, 1.0), "depth": (0.0, 0.5, 1.0)}

# finetune_fn(model, data_root, *, guidance, steps, batch_size, seed[, intervene]) -> fine-tuned copy
FinetuneFn = Callable[..., Pi0Model]
# evaluate_fn(model, *, extras, intervene, data, tasks (None: the dataset's), condition, episodes, seed
#   [, progress]) -> {"successes": int, "episodes": int[, "scenes": [[task, condition, seed]], "outcomes":
#   [bool]]} (per-scene outcomes pair the levels: `slope_test`); `progress(done, total)` (rollouts) is passed
#   only when the caller of run_cell asked for it, so stand-ins without it still work
EvaluateFn = Callable[..., dict]


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """One sweep: a factor, its levels, and how each cell is made and measured.

    mode: "finetune" (object and skill must be) or "inference" (depth only: MixDepth at test time).
    episodes: closed-loop episodes per task and cell, on `tasks` (None: the suite tasks the dataset was
    collected on) under `condition` (a perturbation, e.g. "layout:2"; the paper's sweeps use the layout track).
    probe_episodes: dataset episodes used to measure the quality (None: all). finetune_steps / batch_size /
    seed go to the fine-tuning call.
    """

    factor: str
    levels: tuple[float, ...]
    mode: str = "finetune"
    episodes: int = 20
    tasks: tuple[str, ...] | None = None
    condition: str = "none"
    probe_episodes: int | None = None
    finetune_steps: int = 300
    batch_size: int = 16
    seed: int = 0
    device: str = "cpu"  # where each cell's model runs (guidedvla.devices); not part of a cell's identity
    dtype: str = "float32"  # a bfloat16 cell is another cell; fine-tuning autocasts over float32 weights

    def __post_init__(self):
        if self.factor not in FACTORS:
            raise UserError(f"unknown sweep factor {self.factor!r}; choose one of {', '.join(FACTORS)}")
        if self.mode not in ("finetune", "inference"):
            raise UserError(f"sweep mode {self.mode!r} must be 'finetune' or 'inference'")
        if self.mode == "inference" and self.factor != "depth":
            raise UserError(
                f"the {self.factor} factor is set by fine-tuning; only depth has an inference mode"
            )
        bad = [v for v in self.levels if not 0.0 <= float(v) <= 1.0]
        if bad or not self.levels:
            raise UserError(
                f"sweep levels must be a non-empty list of numbers in [0, 1], got {list(self.levels)}"
            )
        object.__setattr__(self, "levels", tuple(float(v) for v in self.levels))
        if self.tasks is not None:
            object.__setattr__(self, "tasks", tuple(self.tasks))

    @property
    def name(self) -> str:
        return f"{self.factor}-{self.mode}"


# --- what a cell does ------------------------------------------------------------------------------------------


def cell_guidance(base: GuidanceConfig, factor: str, level: float) -> GuidanceConfig:
    """The guidance a cell fine-tunes with (a plain pi0 gains the factor's heads)."""
    if factor == "object":
        g = base if base.uses_object else GuidanceConfig(variant="object")
        return dataclasses.replace(g, object_loss="clamped", object_alpha=level)
    if factor == "skill":
        g = base if base.uses_skill else GuidanceConfig(variant="skill")
        return dataclasses.replace(g, skill_control_gamma=level)
    if not base.uses_depth:
        raise UserError("the depth sweep needs a checkpoint with depth heads (variant depth, all or mixture)")
    return base


def cell_interventions(config: SweepConfig, level: float, depth_stats=None) -> list:
    """What a cell's rollouts apply: for depth, MixDepth at the level with noise of the dataset's feature
    statistics (`depth_stats`, from probes.extract.depth_feature_stats)."""
    return [depth_mix(level, config.seed, depth_stats)] if config.factor == "depth" else []


def depth_probe(
    records, guidance: GuidanceConfig, seed: int = 0, heads: Sequence[int] | None = None
) -> float:
    """Held-out-episode R^2 of a ridge regression from head outputs (the guided layers' depth heads unless
    `heads` names others, concatenated) to the true mean depth of each depth-token cell. R^2 is against each
    cell's training-set mean, so a cell's typical depth alone scores 0."""
    from sklearn.linear_model import Ridge

    if any(r.depth_target is None for r in records):
        raise UserError("the dataset has no depth (observation.depth), so depth quality cannot be measured")
    layers = probe_layers(guidance, records[0].num_layers)
    rows = records[0].rows(layers)
    if heads is None:
        heads = guidance.heads("depth", records[0].head_out.shape[2])
    heads = list(heads)
    x = np.concatenate([r.head_out[:, rows][:, :, heads].reshape(r.num_frames, -1) for r in records])
    y = np.concatenate([r.depth_target for r in records])
    groups = np.concatenate([np.full(r.num_frames, r.episode) for r in records])
    train, test = split_by_episode(groups, seed=seed)
    fit = Ridge(alpha=1.0).fit(x[train], y[train])
    residual = ((fit.predict(x[test]) - y[test]) ** 2).sum()
    total = ((y[test] - y[train].mean(0)) ** 2).sum()
    return float(1.0 - residual / max(total, 1e-12))


def control_heads(guidance: GuidanceConfig, num_heads: int) -> tuple[int, ...] | None:
    """As many heads that never read the depth tokens as there are depth heads (the lowest free ones), for the
    depth probe's control: what the same probe reads from the image, language and state stream alone. None when
    too few exist (the mixture control's depth heads are all heads)."""
    depth, free = guidance.heads("depth", num_heads), guidance.heads("free", num_heads)
    return tuple(free[: len(depth)]) if len(free) >= len(depth) else None


def probe_episodes(config: SweepConfig, frames) -> list[int]:
    """The episodes a cell measures its factor quality on (and takes the depth noise's statistics from)."""
    return frames.episodes[: config.probe_episodes] if config.probe_episodes else frames.episodes


def measure(
    config: SweepConfig, model: Pi0Model, frames, session: Session, level: float, depth_stats=None
) -> dict:
    """The factor quality `model` reaches on the dataset `frames` (from open_frames; see the module
    docstring)."""
    episodes = probe_episodes(config, frames)
    depth = config.factor == "depth"
    spec = ExtractSpec(  # quality at t=1: the first velocity evaluation is all a cell needs to record
        steps="first",
        seed=config.seed,
        depth_delta=level if depth else None,
        depth_stats=depth_stats if depth else None,
    )
    records = extract(model, frames, session, spec, episodes=episodes, progress=False)
    if config.factor == "object":
        obj = grounding(records, model.guidance)["object"]
        return {"value": obj["mass"], "metric": "object mass in mask", "argmax_hit": obj["hit"]}
    if config.factor == "skill":
        head = skill_head(records)
        groups = np.concatenate([np.full(r.num_frames, r.episode) for r in records])
        soft = np.concatenate([r.skill_soft for r in records])
        layers = probe_layers(model.guidance, records[0].num_layers)
        fbar = skill_features(records, layers, model.guidance.heads("skill", model.config.expert.num_heads))
        probe = linear_kl_probe(fbar, soft, groups, seed=config.seed)
        return {
            "value": head["soft_accuracy"] if head else probe["soft_accuracy"],
            "metric": "skill head soft accuracy" if head else "linear probe soft accuracy",
            "linear_probe": probe["soft_accuracy"],
            "linear_probe_shuffled": probe["shuffled"],
        }
    control = control_heads(model.guidance, model.config.expert.num_heads)
    return {
        "value": depth_probe(records, model.guidance, config.seed),
        "metric": "depth probe R^2",
        "delta": level,
        "control_heads": list(control) if control else None,
        "control_r2": depth_probe(records, model.guidance, config.seed, control) if control else None,
    }


# what each factor's quality is measured with (`measure`)
FACTOR_MEASURES = {
    "object": "object mass inside the mask",
    "skill": "skill soft accuracy",
    "depth": "a depth probe's R^2",
}


def factor_labels(factor: str, data: str | Path) -> str | None:
    """The sentence saying which column the dataset (a folder or an opened `Dataset`) lacks for the `factor`
    sweep's quality, or None when it has it (read from the dataset's header: no model is loaded)."""
    from guidedvla.data.open import Dataset, open_dataset

    dataset = data if isinstance(data, Dataset) else open_dataset(data, cache_episodes=1)
    missing = missing_labels(dataset).get(factor)
    if missing is None:
        return None
    return f"the {factor} sweep cannot measure {FACTOR_MEASURES[factor]}: {missing}; add it or sweep another factor"


def dataset_tasks(data: str | Path) -> tuple[str, ...]:
    """The suite tasks a dataset was collected on (its episodes' `task_name`)."""
    from guidedvla.data.open import open_dataset

    source = open_dataset(data, cache_episodes=1)
    names = {source.episode(e).get("task_name") for e in range(source.num_episodes)}
    if None in names or not names:
        raise UserError(
            f"{data} does not say which suite tasks it holds (no task_name); pass the tasks to evaluate"
        )
    return tuple(sorted(names))


def rollout_success(
    model: Pi0Model,
    *,
    extras: dict[str, str],
    intervene: Sequence,
    data: str | Path,
    tasks: Sequence[str] | None,
    condition: str,
    episodes: int,
    seed: int,
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Closed-loop success on the built-in suite (`guidedvla.rollout.evaluate`, the checkpoint's processor) on
    `tasks`, by default the suite tasks the dataset was collected on. `progress(done, total)` is called before
    the first rollout and after each (it may raise to stop). Every cell of a sweep rolls out the same scenes
    with the same flow noise per scene and chunk (`noise_seed=seed`), so the levels' outcomes pair scene by
    scene."""
    from guidedvla import rollout
    from guidedvla.sim.perturb import Perturbation

    processor = saved_processor(model.config, extras, "the swept checkpoint")
    tasks = list(tasks or dataset_tasks(data))
    if progress is not None:
        progress(0, len(tasks) * episodes)  # a stop asked for while the cell fine-tuned or measured
    result = rollout.evaluate(
        rollout.InterventionPolicy(model, intervene),
        processor,
        tasks,
        [Perturbation.parse(condition)],
        episodes,
        seed=rollout.DEFAULT_EVAL_SEED + seed,
        workers=1,
        progress=False,
        on_episode=progress,
        noise_seed=seed,
    )
    row = next(r for r in result.summary() if r["task"] == "all")
    return {
        "successes": int(row["successes"]),
        "episodes": int(row["episodes"]),
        "scenes": [[e["task"], e["condition"], e["seed"]] for e in result.episodes],
        "outcomes": [bool(e["success"]) for e in result.episodes],
    }


def default_finetune(model: Pi0Model, data: str | Path, **kwargs) -> Pi0Model:
    """`guidedvla.train.finetune` (prefix frozen, the guided heads' losses from `guidance`)."""
    from guidedvla.train import finetune

    return finetune(model, data, **kwargs)


class FeatureNoise:
    """Matched noise mixed into the depth features, `mix_with_noise(f, delta)`, fresh on every call (seeded by
    seed + call count): what a depth cell fine-tunes on (`Pi0Model.depth_noise`, any depth encoder)."""

    def __init__(self, delta: float, seed: int, depth_stats=None):
        self.delta, self.seed, self.calls = float(delta), int(seed), 0
        self.mix = depth_mix(delta, seed, depth_stats)

    def __call__(self, feats: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        return mix_with_noise(feats, self.delta, self.seed + self.calls, self.mix.mean, self.mix.std)


def _finetune(fn: FinetuneFn, model, data, config: SweepConfig, level: float, depth_stats=None) -> Pi0Model:
    kwargs: dict[str, Any] = {
        "guidance": cell_guidance(model.guidance, config.factor, level),
        "steps": config.finetune_steps,
        "batch_size": config.batch_size,
        "seed": config.seed,
    }
    if config.factor != "depth":
        return fn(model, data, **kwargs)
    # the noise goes on a copy: `model` is the process's one object for its checkpoint (the workbench may be
    # drawing from it meanwhile)
    noisy = copy.deepcopy(model)
    noisy.depth_noise = FeatureNoise(level, config.seed, depth_stats)
    tuned = fn(noisy, data, **kwargs)
    tuned.depth_noise = None  # the checkpoint keeps the clean features; measure and evaluate mix them again
    return tuned


def run_cell(
    session_root: str,
    checkpoint: str,
    data: str,
    config: SweepConfig,
    level: float,
    finetune_fn: FinetuneFn | None = None,
    evaluate_fn: EvaluateFn | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Run one cell if it is not done and no live process runs it; returns its stored state.

    `progress(done, total)` follows the cell's rollouts (given to evaluate_fn). It may raise to stop the cell
    between rollouts: the cell is then marked failed with the error "cancelled" and the exception goes on. Failed,
    not pending again: the cell's file says what happened to it, the next `claim()` retries it all the same, and
    a fine-tuned cell resumes after its saved fine-tuning."""
    from guidedvla import rollout

    session = Session.open(session_root)
    cell = session.cell(config.name, cell_params(session, checkpoint, data, config, level))
    if not cell.claim():
        return cell.state()
    stop: list[BaseException] = []  # what `progress` raised, told apart from the cell's own failures

    def report(done: int, total: int) -> None:
        try:
            progress(done, total)
        except BaseException as err:
            stop.append(err)
            raise

    try:
        model = load_model(session, checkpoint, device=config.device, dtype=config.dtype)
        extras = model_extras(model)
        frames = open_frames(data, model)  # the tuned model below shares the config, so the same frames
        stats = None  # the depth noise's statistics: the clean features' over the measured episodes
        if config.factor == "depth":
            stats = depth_feature_stats(model, frames, probe_episodes(config, frames))
        if config.mode == "finetune":
            tuned = session.root / "models" / f"{config.name}-{cell.key}.safetensors"
            if not tuned.exists():  # else an interrupted cell resumes after its fine-tuning
                fitted = _finetune(finetune_fn or default_finetune, model, data, config, level, stats)
                save_checkpoint(tuned, fitted.eval(), extras)
            model = load_model(session, tuned, device=config.device, dtype=config.dtype)
        quality = measure(config, model, frames, session, level, stats)
        evaluate = evaluate_fn or rollout_success
        outcome = evaluate(
            model,
            extras=extras,
            intervene=cell_interventions(config, level, stats),
            data=data,
            tasks=config.tasks,
            condition=config.condition,
            episodes=config.episodes,
            seed=config.seed,
            **({"progress": report} if progress is not None else {}),
        )
        k, n = int(outcome["successes"]), int(outcome["episodes"])
        cell.finish(
            {
                "factor": config.factor,
                "mode": config.mode,
                "level": level,
                "quality": quality,
                "success": k / n if n else 0.0,
                "successes": k,
                "episodes": n,
                "ci": list(rollout.wilson_interval(k, n)),
                **{key: outcome[key] for key in ("scenes", "outcomes") if key in outcome},
            }
        )
    except BaseException as err:
        cell.fail("cancelled" if stop and err is stop[0] else f"{type(err).__name__}: {err}")
        raise
    return cell.state()


def cell_params(session: Session, checkpoint: str, data: str, config: SweepConfig, level: float) -> dict:
    """Everything a cell's result depends on (content ids, not paths)."""
    params = {k: v for k, v in dataclasses.asdict(config).items() if k not in ("levels", "device", "dtype")}
    if config.dtype != "float32":  # float32 cells keep the key they had before dtypes existed
        params["dtype"] = config.dtype
    return (
        params
        | {
            "level": float(level),
            "checkpoint": session.bind_checkpoint(checkpoint),
            "dataset": session.bind_dataset(data),
        }
        | ({"depth_noise": "dataset feature statistics"} if config.factor == "depth" else {})
        | {"rollout_noise": ROLLOUT_NOISE}
    )


def _worker_init() -> None:
    torch.set_num_threads(1)  # workers share the cores


def run_sweep(
    config: SweepConfig,
    checkpoint: str | Path,
    data: str | Path,
    session_dir: str | Path,
    *,
    workers: int = 2,
    ray_address: str | None = None,
    finetune_fn: FinetuneFn | None = None,
    evaluate_fn: EvaluateFn | None = None,
) -> list[dict]:
    """Run the sweep's pending cells (done ones are read back) and return the curve: one row per level,
    sorted by level, with the measured quality, success and its Wilson interval.

    workers: local processes (0 or 1: in this process). ray_address: run cells as Ray tasks on that cluster
    ("local" starts a 2-CPU local one). A cell that fails is recorded as failed and reported as an error."""
    from guidedvla.demo import resolve

    checkpoint, data = str(resolve(checkpoint).resolve()), str(resolve(data).resolve())  # demo:NAME too
    if not Path(checkpoint).exists():
        raise UserError(f"checkpoint {checkpoint} does not exist; pass a .safetensors file")
    if is_official_checkpoint(checkpoint):
        raise UserError(
            f"{checkpoint} is an official GuidedVLA checkpoint: the sweeps fine-tune on and roll out in the "
            "built-in suite, whose robot and data pipeline it was not trained for"
        )
    lacking = factor_labels(config.factor, data)
    if lacking is not None:
        raise UserError(lacking)
    session = Session.open(session_dir, create=True)
    pending = [
        level
        for level in config.levels
        if session.cell(config.name, cell_params(session, checkpoint, data, config, level)).status != "done"
    ]
    args = [
        (str(session.root), checkpoint, data, config, level, finetune_fn, evaluate_fn) for level in pending
    ]
    errors = run_tasks(run_cell, args, [f"level {a[4]}" for a in args], workers, ray_address)
    rows = []
    for level in config.levels:
        cell = session.cell(config.name, cell_params(session, checkpoint, data, config, level))
        state = cell.state()
        rows.append(
            state["result"] if state["status"] == "done" else {"level": level, "error": state["error"]}
        )
    if errors and all("error" in r for r in rows):
        raise UserError(f"every cell of the {config.name} sweep failed; first error: {errors[0]}")
    return rows


def run_tasks(
    fn: Callable,
    args: Sequence[tuple],
    labels: Sequence[str],
    workers: int,
    ray_address: str | None = None,
    on_done: Callable[[int], None] | None = None,
) -> list[str]:
    """`fn(*a)` for each `a` of `args` (the sweeps' cells, the head scan's arms and shares of cells): in this
    process (workers 0 or 1), in a local pool of `workers` spawned one-thread processes, or as Ray tasks on the
    cluster at `ray_address`. A UserError is raised as it is; other failures come back as "LABEL: Type: message"
    (the task's label). `on_done(i)` follows each task that ends (i: its index in `args`; it may raise to stop).
    Returns those messages; the tasks' own results are what they stored (cells, cache)."""
    errors = []
    done = on_done or (lambda i: None)
    if ray_address is not None:
        with connect(ray_address) as ray:
            task = ray.remote(num_cpus=1)(fn)
            refs = [task.remote(*a) for a in args]
            for i, ref in enumerate(refs):
                try:
                    ray.get(ref)
                except Exception as err:
                    cause = user_error(err)
                    if cause is not None:
                        raise cause from None
                    errors.append(f"{labels[i]}: {type(err).__name__}: {err}")
                done(i)
    elif workers <= 1:
        for i, a in enumerate(args):
            try:
                fn(*a)
            except UserError:
                raise
            except Exception as err:
                errors.append(f"{labels[i]}: {type(err).__name__}: {err}")
            done(i)
    else:
        context = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(
            workers, mp_context=context, initializer=_worker_init
        ) as pool:
            futures = {pool.submit(fn, *a): i for i, a in enumerate(args)}
            try:
                for future in concurrent.futures.as_completed(futures):
                    err = future.exception()
                    if isinstance(err, UserError):
                        raise err
                    if err is not None:
                        errors.append(f"{labels[futures[future]]}: {type(err).__name__}: {err}")
                    done(futures[future])
            except BaseException:
                pool.shutdown(cancel_futures=True)  # what has not started never starts
                raise
    return errors


def sweep_rows(session: Session) -> dict[str, list[dict]]:
    """The done cells of every sweep in `session`, by sweep name, sorted by level (for reports)."""
    out: dict[str, list[dict]] = {}
    for cell in session.cells():
        result = cell.result
        if result is not None and "level" in cell.params:  # not the head scan's closed-loop arms
            out.setdefault(cell.sweep, []).append(result | {"checkpoint": cell.params["checkpoint"]})
    return {name: sorted(rows, key=lambda r: r["level"]) for name, rows in sorted(out.items())}


# --- does success depend on the quality? ------------------------------------------------------------------------

SLOPE_RESOLVE = (
    0.10  # a slope is resolved when its interval excludes 0 or is narrower than +-10 points per unit
)
SLOPE_RESAMPLES = 2000


def slope_test(rows: Sequence[dict], seed: int = 0, resamples: int = SLOPE_RESAMPLES) -> dict:
    """The least-squares slope of closed-loop success on the measured quality across a sweep's done cells, with a
    95% percentile interval from a paired bootstrap over scenes (one resample of the scenes applied to every
    level, as the levels ran the same scenes with the same noise), and the paired difference between the cells of
    lowest and highest quality (`guidedvla.stats.paired`). `resolved`: the interval excludes 0 or its half-width
    is at most 10 points of success per unit of quality; `scenes_needed`, else, scales the scenes to reach that
    half-width (half-width ~ 1/sqrt(scenes)). A session may hold one sweep from several runs (another checkpoint,
    more episodes): the test reads the largest set of done cells of one checkpoint on the same scenes, and cells
    without per-scene outcomes (from before they were kept) are left out. `verdict`: the result in one sentence."""
    runs: dict[tuple, list[dict]] = {}
    for r in rows:
        if "error" not in r and "outcomes" in r:
            runs.setdefault((str(r.get("checkpoint")), repr(r["scenes"])), []).append(r)
    done = max(runs.values(), key=len, default=[])
    if len(done) < 2:
        return {
            "slope": None,
            "verdict": "no slope: fewer than two done cells with per-scene outcomes on one set of scenes",
        }
    q = np.array([r["quality"]["value"] for r in done], np.float64)
    if not np.all(np.isfinite(q)) or np.ptp(q) == 0:
        return {"slope": None, "verdict": "no slope: the measured quality did not vary across the cells"}
    y = np.array([r["outcomes"] for r in done], np.float64)  # [levels, scenes]
    qc = q - q.mean()

    def fit(means: np.ndarray) -> np.ndarray:  # means [levels, ...] -> slope [...]
        return np.tensordot(qc, means - means.mean(0), axes=(0, 0)) / (qc @ qc)

    n = y.shape[1]
    slope = float(fit(y.mean(1)))
    picks = np.random.default_rng(seed).integers(0, n, (resamples, n))
    boots = fit(y[:, picks].mean(2))  # [resamples]
    lo, hi = (float(v) for v in np.percentile(boots, [2.5, 97.5]))
    half = (hi - lo) / 2
    resolved = lo > 0 or hi < 0 or half <= SLOPE_RESOLVE
    needed = None if resolved else int(np.ceil(n * (half / SLOPE_RESOLVE) ** 2))
    low, high = int(np.argmin(q)), int(np.argmax(q))
    extremes = paired(done[low]["outcomes"], done[high]["outcomes"])
    metric = done[0]["quality"].get("metric", "quality")
    said = (
        f"slope of success on {metric}: {100 * slope:+.1f} points per unit [{100 * lo:+.1f}, {100 * hi:+.1f}]"
    )
    said += f" (paired bootstrap over {n} scenes, {len(done)} cells): "
    if lo > 0 or hi < 0:
        said += "resolved, the interval excludes 0"
    elif resolved:
        said += "resolved, flat within +-10 points per unit"
    else:
        said += f"unresolved at {n} scenes; about {needed} would narrow it to +-10 points per unit"
    return {
        "slope": slope,
        "ci95": [lo, hi],
        "scenes": n,
        "cells": len(done),
        "quality": q.tolist(),
        "resolved": resolved,
        "scenes_needed": needed,
        "lowest_vs_highest": extremes | {"levels": [done[low]["level"], done[high]["level"]]},
        "interval": f"95% percentile interval, {resamples} paired bootstrap resamples of the scenes",
        "verdict": said,
    }

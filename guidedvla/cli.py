"""`guidedvla` command line. Subcommands are registered through the `guidedvla.commands` entry-point group
(pyproject.toml), so packages above the core (sessions, probes) add theirs without the core importing them.

A subcommand module exposes `register(subparsers) -> None`; the parser it adds sets `func(args) -> int`.
Errors meant for the user are raised as `UserError` and printed as one sentence, never as a traceback.

Every console script (`guidedvla`, `guidedvla-probe`, `guidedvla-sweep`) builds its parser from `Parser` and
types its arguments with the types below, so a path or a number is checked once, while parsing, before any
work starts: `existing_path` and `dataset_path` resolve `demo:NAME` (guidedvla.demo) and check the input is
there, `output_file` / `output_folder` check the output can be written, and the number types refuse zero,
negative or non-finite values where they make no sense.
"""

from __future__ import annotations

import argparse
import functools
import math
import os
import sys
from collections.abc import Callable
from importlib.metadata import entry_points
from pathlib import Path

from guidedvla.demo import resolve
from guidedvla.errors import UserError


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are a UserError (one line on stderr, exit 2, via `run`) instead of usage
    text and SystemExit; its subparsers are Parsers too."""

    def error(self, message: str) -> None:  # type: ignore[override]
        # argparse says "argument --ckpt: ..."; the flag alone reads as the rest of the project's sentences
        raise UserError(f"{message.removeprefix('argument ')} (see `{self.prog} --help`)")


def _argument_type(convert: Callable[[str], object]) -> Callable[[str], object]:
    """An argparse type from `convert`: a UserError it raises becomes argparse's error for that flag."""

    @functools.wraps(convert)
    def parse(text: str):
        try:
            return convert(text)
        except UserError as err:
            raise argparse.ArgumentTypeError(str(err)) from None

    return parse


@_argument_type
def existing_path(text: str) -> str:
    """A file or folder to read (checkpoint, depth encoder); `demo:NAME` resolves to the shipped asset."""
    path = resolve(text)
    if not path.exists():
        raise UserError(f"{text} does not exist; pass an existing file or folder, or demo:NAME")
    return str(path)


@_argument_type
def dataset_path(text: str) -> str:
    """A LeRobot dataset folder (v3.0 or v2.1) to read; `demo:data` resolves to the shipped episodes."""
    path = resolve(text)
    if not (path / "meta" / "info.json").is_file():
        raise UserError(
            f"{text} is not a LeRobot dataset (no meta/info.json); pass the root folder of a LeRobot v3.0 or "
            "v2.1 dataset (e.g. one `guidedvla collect` wrote), or demo:data"
        )
    return str(path)


@_argument_type
def camera_map(text: str) -> str:
    """`SLOT=KEY,...` (checked for form here, for its keys when the dataset opens: `guidedvla.data.open`)."""
    from guidedvla.data.open import parse_cameras

    parse_cameras(text, what="the mapping")
    return text


def add_cameras_argument(parser: argparse.ArgumentParser) -> None:
    """`--cameras front=KEY,wrist=KEY`: which dataset camera fills which of the model's camera slots."""
    parser.add_argument(
        "--cameras",
        type=camera_map,
        metavar="SLOT=KEY,...",
        help="map dataset cameras to the model's camera slots, e.g. front=observation.images.image,"
        "wrist=observation.images.wrist_image (default: inferred from the camera names, and printed)",
    )


def open_data(data: str, cameras: str | None, quiet: bool = False):
    """The dataset of `--data` under the mapping of `--cameras` (`guidedvla.data.open_dataset`), with the
    mapping printed, so a user sees which camera feeds which slot, unless every camera keeps its own name (the
    suite's `observation.images.X`) and none was mapped."""
    from guidedvla.data.open import open_dataset

    dataset = open_dataset(data, cameras)
    renamed = any(dataset.source_key(c) != c for c in dataset.camera_keys)
    if not quiet and (renamed or cameras is not None):
        print(dataset.describe_cameras())
    return dataset


def _check_writable(path: Path, folder: bool) -> None:
    """UserError unless `path` (a file, or a folder when `folder`) can be created or written over."""
    if path.exists() and path.is_dir() != folder:
        raise UserError(
            f"{path} is {'a file' if folder else 'a folder'}; pass a {'folder' if folder else 'file'}"
        )
    # writes go through a temp file beside the output, so the folder that holds it must be writable
    holder = path if folder else path.parent
    existing = next(p for p in (holder, *holder.parents) if p.exists())
    if not existing.is_dir():
        raise UserError(f"{path} cannot be created: {existing} is a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise UserError(f"{path} cannot be written: {existing} is not writable")


@_argument_type
def output_file(text: str) -> str:
    """A file to write (created with its folders, or replaced); checked to be writable while parsing."""
    _check_writable(Path(text), folder=False)
    return text


@_argument_type
def output_folder(text: str) -> str:
    """A folder to write into (created, or reused); checked to be writable while parsing."""
    _check_writable(Path(text), folder=True)
    return text


def _int(text: str, least: int, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise UserError(f"{text!r} is not a whole number") from None
    if value < least:
        raise UserError(f"{value} is {what}; pass at least {least}")
    return value


@_argument_type
def positive_int(text: str) -> int:
    """A whole number of at least 1 (a count, a batch size)."""
    return _int(text, 1, "not positive")


@_argument_type
def non_negative_int(text: str) -> int:
    """A whole number of at least 0 (steps that may be skipped, a seed, an index)."""
    return _int(text, 0, "negative")


@_argument_type
def port_number(text: str) -> int:
    """A TCP port, 0 to 65535 (0: any free one)."""
    value = _int(text, 0, "negative")
    if value > 65535:
        raise UserError(f"{value} is not a TCP port; pass 0 to 65535")
    return value


def _float(text: str) -> float:
    """A number that is neither NaN nor infinite."""
    try:
        value = float(text)
    except ValueError:
        raise UserError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise UserError(f"{text!r} is not a finite number")
    return value


finite_float = _argument_type(_float)


@_argument_type
def positive_float(text: str) -> float:
    """A finite number above 0 (a learning rate)."""
    value = _float(text)
    if value <= 0:
        raise UserError(f"{value:g} is not positive; pass a number above 0")
    return value


def add_tokenizer_argument(parser: argparse.ArgumentParser) -> None:
    """`--tokenizer PATH`: the PaliGemma SentencePiece model of an imported checkpoint (official GuidedVLA,
    openpi, lerobot: the tokenizer is not in the weights); without it a `tokenizer.model` beside the weights."""
    parser.add_argument(
        "--tokenizer",
        type=existing_path,
        help="PaliGemma SentencePiece tokenizer.model of an imported checkpoint (official GuidedVLA, openpi, "
        "lerobot; default: the one beside its weights); checkpoints written by this project carry their own",
    )


@_argument_type
def _device_name(text: str) -> str:
    name = text.strip().lower()
    index = name.removeprefix("cuda:")
    if name in ("auto", "cpu", "cuda") or (name.startswith("cuda:") and index.isdigit()):
        return name
    raise UserError(f"{text!r} is not a device; pass auto, cpu, cuda or cuda:N")


def device_arg(text: str) -> str:
    """`auto` (cuda if torch sees one, else cpu), `cpu`, `cuda` or `cuda:N`, resolved to the device name. A CUDA
    device torch cannot see is a UserError with the exact sentence (not argparse's "argument --device:" form)."""
    name = _device_name(text)
    if name == "cpu":
        return name
    import torch

    if not torch.cuda.is_available():
        if name == "auto":
            return "cpu"
        raise UserError(
            f"--device {name}: no CUDA device is visible to torch (torch.cuda.is_available() is False); "
            "use --device cpu or auto"
        )
    if name == "auto":
        return "cuda"
    count = torch.cuda.device_count()
    if name.startswith("cuda:") and int(name[5:]) >= count:
        raise UserError(
            f"--device {name}: torch sees {count} CUDA device(s), cuda:0 to cuda:{count - 1}; "
            "pass one of them, cuda, or auto"
        )
    return name


@_argument_type
def dtype_arg(text: str) -> str:
    """float32 or bfloat16 (`guidedvla.devices`: what bfloat16 casts, as openpi serves pi0)."""
    if text in ("float32", "bfloat16"):
        return text
    raise UserError(f"{text!r} is not a supported dtype; pass float32 or bfloat16")


def add_device_arguments(parser: argparse.ArgumentParser) -> None:
    """`--device auto|cpu|cuda[:N]` and `--dtype float32|bfloat16`, on every command that runs a model."""
    parser.add_argument(
        "--device",
        type=device_arg,
        default="auto",
        help="where the model runs: auto (cuda if torch sees one, else cpu, the default), cpu, cuda or cuda:N",
    )
    parser.add_argument(
        "--dtype",
        type=dtype_arg,
        default="float32",
        help="float32 (default) or bfloat16 (weights and matmuls of the LM and action expert in bfloat16, as "
        "openpi serves pi0; captures and actions stay float32)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="guidedvla", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for ep in sorted(entry_points(group="guidedvla.commands"), key=lambda e: e.name):
        try:
            register = ep.load()
        except ImportError as err:  # one broken plugin must not take the whole command line down
            print(f"warning: subcommand {ep.name!r} is unavailable ({err})", file=sys.stderr)
            continue
        register(sub)
    return parser


def run(func, args) -> int:
    """Run a command function, turning UserError (and bad-input errors it wraps) into one line on stderr."""
    try:
        return int(func(args) or 0)
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into `head` and closed: not an error of ours
        sys.stderr.close()
        return 0


def dispatch(parser: argparse.ArgumentParser, argv: list[str] | None) -> int:
    """Parse `argv` and run the chosen command's `func(args)`; bad arguments are one line on stderr, like any
    UserError the command raises (exit 2)."""

    def command(_) -> int:
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.print_help()
            return 1
        return args.func(args)

    return run(command, None)


def main(argv: list[str] | None = None) -> int:
    return dispatch(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())

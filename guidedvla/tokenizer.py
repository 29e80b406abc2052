"""Language tokenisers.

pi0 uses PaliGemma's SentencePiece model (`encode(clean(prompt), add_bos=True) + encode("\\n")`, padded with id 0
to max_len, see openpi `models/tokenizer.py`): `SentencePieceTokenizer`, loaded from a local `tokenizer.model` with
`load_sentencepiece` (official checkpoints). The built-in suite trains with `WordTokenizer`, a word-level
tokeniser whose vocabulary is stored inside the checkpoint. Both tokenise a batch the same way (`tokens, masks =
tokenizer(prompts, max_len)`) and serialise to JSON with a "type" that `tokenizer_from_json` dispatches on.

pi0.5 prompts (`guidedvla.processor.pi05_prompt`: "Task: ..., State: ...;\nAction: ") are complete: lerobot's
pi05 pipeline tokenises them as written, `<bos>` + their tokens with nothing cleaned or appended (`encode_prompt`,
`tokenizer(prompts, max_len, full_prompts=True)`).
"""

from __future__ import annotations

import base64
import json
import re
from collections.abc import Sequence
from pathlib import Path

import sentencepiece
import torch

from guidedvla.errors import UserError

PAD_ID = 0
UNK_ID = 1
BOS_ID = 2
NEWLINE_ID = 3
_SPECIALS = ["<pad>", "<unk>", "<bos>", "\n"]


def clean_prompt(text: str) -> str:
    # openpi PaligemmaTokenizer: strip, "_" -> space, newline -> space
    return text.strip().replace("_", " ").replace("\n", " ")


def pad_ids(sequences: Sequence[list[int]], max_len: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Right-padded token ids [B, max_len] (pad id 0) and validity masks; longer sequences are cut to max_len
    (openpi: `tokens[:max_len]`, every mask entry True)."""
    tokens = torch.full((len(sequences), max_len), PAD_ID, dtype=torch.long)
    masks = torch.zeros((len(sequences), max_len), dtype=torch.bool)
    for b, ids in enumerate(sequences):
        ids = ids[:max_len]
        tokens[b, : len(ids)] = torch.tensor(ids, dtype=torch.long)
        masks[b, : len(ids)] = True
    return tokens, masks


class _Batched:
    """The batch call both tokenizers share, over their `encode` (a pi0 task) and `encode_prompt` (a pi0.5
    prompt)."""

    def __call__(
        self, texts: list[str], max_len: int, full_prompts: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Right-padded token ids [B, max_len] and validity masks; over-long prompts are truncated. Tasks as pi0
        reads them (`encode`), or complete pi0.5 prompts (`encode_prompt`) with `full_prompts`."""
        encode = self.encode_prompt if full_prompts else self.encode
        return pad_ids([encode(t) for t in texts], max_len)


class WordTokenizer(_Batched):
    """Lower-cased word/punctuation tokens over a fixed vocabulary; ids 0..3 are pad, unk, bos and newline."""

    def __init__(self, words: list[str]):
        self.vocab = list(_SPECIALS) + sorted(set(words) - set(_SPECIALS))
        self._ids = {w: i for i, w in enumerate(self.vocab)}

    @staticmethod
    def split(text: str) -> list[str]:
        return re.findall(r"[a-z0-9]+|[^\sa-z0-9]", clean_prompt(text).lower())

    @staticmethod
    def split_prompt(prompt: str) -> list[str]:
        """The words of a complete prompt as written: `split`'s words and punctuation, a newline kept as the
        newline token (PaliGemma's "\n" piece), nothing cleaned."""
        return re.findall(r"[a-z0-9]+|\n|[^\sa-z0-9]", prompt.lower())

    @classmethod
    def from_texts(cls, texts: list[str]) -> WordTokenizer:
        return cls([w for t in texts for w in cls.split(t)])

    @property
    def vocab_size(self) -> int:
        return len(self.vocab)

    def encode(self, text: str) -> list[int]:
        return [BOS_ID] + [self._ids.get(w, UNK_ID) for w in self.split(text)] + [NEWLINE_ID]

    def encode_prompt(self, prompt: str) -> list[int]:
        """A complete (pi0.5) prompt: bos + the ids of `split_prompt`, no newline appended."""
        return [BOS_ID] + [self._ids.get(w, UNK_ID) for w in self.split_prompt(prompt)]

    def to_json(self) -> str:
        return json.dumps({"type": "word", "vocab": self.vocab})

    @classmethod
    def from_json(cls, text: str) -> WordTokenizer:
        data = json.loads(text)
        if data.get("type") != "word":
            raise ValueError(f"not a word tokenizer: type={data.get('type')!r}")
        return cls(data["vocab"][len(_SPECIALS) :])


class SentencePieceTokenizer(_Batched):
    """A SentencePiece model (PaliGemma's `tokenizer.model` for official checkpoints) tokenising as openpi's
    `PaligemmaTokenizer` does for pi0: `encode(clean_prompt(p), add_bos=True) + encode("\\n")`, right-padded with
    id 0, cut at max_len. The model proto travels inside `to_json`, so a re-saved checkpoint needs no file.
    UserError, naming `what` (the file), when the proto does not parse or is empty (no pieces: an empty file
    parses, then fails at the first encode)."""

    def __init__(self, proto: bytes, what: str = "the SentencePiece model"):
        self.proto = bytes(proto)
        try:
            self._sp = sentencepiece.SentencePieceProcessor(model_proto=self.proto)
            pieces = self._sp.vocab_size()
        except RuntimeError:  # sentencepiece's error for a proto that does not parse
            pieces = 0
        if pieces == 0:  # an empty proto parses into a model of no pieces
            raise UserError(
                f"{what} is not a SentencePiece model (it is empty or does not parse); pass the PaliGemma "
                "tokenizer.model with --tokenizer"
            )

    @property
    def vocab_size(self) -> int:
        return int(self._sp.vocab_size())

    def encode(self, text: str) -> list[int]:
        # "\n" is encoded on its own: pi0's "start of answer" token after the prompt
        return list(self._sp.encode(clean_prompt(text), add_bos=True)) + list(self._sp.encode("\n"))

    def encode_prompt(self, prompt: str) -> list[int]:
        """A complete (pi0.5) prompt as lerobot's TokenizerProcessorStep and openpi tokenise it: the whole string
        with <bos>, nothing cleaned or appended."""
        return list(self._sp.encode(prompt, add_bos=True))

    def to_json(self) -> str:
        return json.dumps({"type": "sentencepiece", "model": base64.b64encode(self.proto).decode("ascii")})

    @classmethod
    def from_json(cls, text: str) -> SentencePieceTokenizer:
        data = json.loads(text)
        if data.get("type") != "sentencepiece":
            raise ValueError(f"not a sentencepiece tokenizer: type={data.get('type')!r}")
        return cls(base64.b64decode(data["model"]), "the checkpoint's SentencePiece tokenizer")


Tokenizer = WordTokenizer | SentencePieceTokenizer
_TYPES: dict[str, type[WordTokenizer] | type[SentencePieceTokenizer]] = {
    "word": WordTokenizer,
    "sentencepiece": SentencePieceTokenizer,
}


def tokenizer_from_json(text: str) -> Tokenizer:
    """The tokenizer a checkpoint stored (`to_json` of either kind, told apart by its "type")."""
    kind = json.loads(text).get("type")
    if kind not in _TYPES:
        raise UserError(
            f"the checkpoint's tokenizer has type {kind!r}, not one of {sorted(_TYPES)}; re-save the checkpoint"
        )
    return _TYPES[kind].from_json(text)


def load_sentencepiece(path: str | Path) -> SentencePieceTokenizer:
    """The SentencePiece model at `path` (e.g. PaliGemma's `tokenizer.model`); UserError when the file is missing,
    empty or is not a SentencePiece model."""
    path = Path(path)
    if not path.is_file():
        raise UserError(
            f"tokenizer file {path} does not exist; pass the PaliGemma tokenizer.model with --tokenizer"
        )
    return SentencePieceTokenizer(path.read_bytes(), str(path))


def check_vocab(
    tokenizer: Tokenizer, vocab_size: int, what: str, fix: str = "use the tokenizer the checkpoint was trained with"
) -> None:
    """UserError when `tokenizer` (named `what`) can emit ids past the model's `vocab_size` embedding rows; `fix`
    says what to do."""
    if tokenizer.vocab_size > vocab_size:
        raise UserError(
            f"{what} has a vocabulary of {tokenizer.vocab_size} tokens but the model embeds only {vocab_size}; {fix}"
        )

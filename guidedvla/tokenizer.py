"""Language tokenisers.

pi0 uses PaliGemma's SentencePiece model (`encode(clean(prompt), add_bos=True) + encode("\\n")`, padded with id 0
to max_len, see openpi `models/tokenizer.py`). That model file cannot be fetched here, so the built-in suite uses a
word-level tokeniser whose vocabulary is stored inside the checkpoint; a real PaliGemma tokeniser can be used by
pointing `SentencePieceTokenizer` at a local `tokenizer.model`.
"""

from __future__ import annotations

import json
import re

import torch

PAD_ID = 0
UNK_ID = 1
BOS_ID = 2
NEWLINE_ID = 3
_SPECIALS = ["<pad>", "<unk>", "<bos>", "\n"]


def clean_prompt(text: str) -> str:
    # openpi PaligemmaTokenizer: strip, "_" -> space, newline -> space
    return text.strip().replace("_", " ").replace("\n", " ")


class WordTokenizer:
    """Lower-cased word/punctuation tokens over a fixed vocabulary; ids 0..3 are pad, unk, bos and newline."""

    def __init__(self, words: list[str]):
        self.vocab = list(_SPECIALS) + sorted(set(words) - set(_SPECIALS))
        self._ids = {w: i for i, w in enumerate(self.vocab)}

    @staticmethod
    def split(text: str) -> list[str]:
        return re.findall(r"[a-z0-9]+|[^\sa-z0-9]", clean_prompt(text).lower())

    @classmethod
    def from_texts(cls, texts: list[str]) -> WordTokenizer:
        return cls([w for t in texts for w in cls.split(t)])

    @property
    def vocab_size(self) -> int:
        return len(self.vocab)

    def encode(self, text: str) -> list[int]:
        return [BOS_ID] + [self._ids.get(w, UNK_ID) for w in self.split(text)] + [NEWLINE_ID]

    def __call__(self, texts: list[str], max_len: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Right-padded token ids [B, max_len] and validity masks; over-long prompts are truncated."""
        tokens = torch.full((len(texts), max_len), PAD_ID, dtype=torch.long)
        masks = torch.zeros((len(texts), max_len), dtype=torch.bool)
        for b, text in enumerate(texts):
            ids = self.encode(text)[:max_len]
            tokens[b, : len(ids)] = torch.tensor(ids)
            masks[b, : len(ids)] = True
        return tokens, masks

    def to_json(self) -> str:
        return json.dumps({"type": "word", "vocab": self.vocab})

    @classmethod
    def from_json(cls, text: str) -> WordTokenizer:
        data = json.loads(text)
        if data.get("type") != "word":
            raise ValueError(f"not a word tokenizer: type={data.get('type')!r}")
        return cls(data["vocab"][len(_SPECIALS) :])

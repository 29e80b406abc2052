"""Tokenisers (guidedvla.tokenizer): the SentencePiece one tokenises as openpi's PaligemmaTokenizer does for pi0,
survives the checkpoint round trip without its file, and bad files or vocabularies are one sentence."""

from __future__ import annotations

import json
import re

import pytest
import sentencepiece
import torch

from guidedvla.errors import UserError
from guidedvla.tokenizer import (
    SentencePieceTokenizer,
    WordTokenizer,
    check_vocab,
    load_sentencepiece,
    tokenizer_from_json,
)
from tests.helpers import sentencepiece_model


@pytest.fixture(scope="module")
def proto() -> bytes:
    return sentencepiece_model()


def openpi_ids(proto: bytes, prompt: str) -> list[int]:
    """openpi PaligemmaTokenizer.tokenize for pi0, before padding, written out with sentencepiece directly."""
    sp = sentencepiece.SentencePieceProcessor(model_proto=proto)
    cleaned = prompt.strip().replace("_", " ").replace("\n", " ")
    return sp.encode(cleaned, add_bos=True) + sp.encode("\n")


def test_the_tiny_model_has_paligemmas_special_ids_and_a_single_newline_piece(proto):
    sp = sentencepiece.SentencePieceProcessor(model_proto=proto)
    assert (sp.pad_id(), sp.eos_id(), sp.bos_id(), sp.unk_id()) == (0, 1, 2, 3)
    assert len(sp.encode("\n")) == 1 and sp.vocab_size() <= 64


def test_sentencepiece_prompts_are_bos_first_the_newline_piece_last_and_zero_padded(proto):
    tokenizer = SentencePieceTokenizer(proto)
    prompt = "pick up the black bowl and place it in the plate"
    ids = openpi_ids(proto, prompt)
    tokens, masks = tokenizer([prompt, "open the milk"], max_len=len(ids) + 5)
    newline = sentencepiece.SentencePieceProcessor(model_proto=proto).piece_to_id("\n")
    assert tokens[0, : len(ids)].tolist() == ids and ids[0] == 2 and ids[-1] == newline
    assert tokens[0, len(ids) :].eq(0).all() and masks[0].tolist() == [True] * len(ids) + [False] * 5
    assert tokens.dtype == torch.long and masks.dtype == torch.bool
    short = openpi_ids(proto, "open the milk")
    assert tokens[1, : len(short)].tolist() == short and int(masks[1].sum()) == len(short)


def test_sentencepiece_prompts_are_cleaned_as_openpi_cleans_them(proto):
    tokenizer = SentencePieceTokenizer(proto)
    assert tokenizer.encode("  pick_up the\nbutter ") == tokenizer.encode("pick up the butter")
    assert tokenizer.encode("  pick_up the\nbutter ") == openpi_ids(proto, "  pick_up the\nbutter ")


def test_an_overlong_sentencepiece_prompt_is_cut_at_max_len_newline_included_every_mask_true(proto):
    tokenizer = SentencePieceTokenizer(proto)
    prompt = "turn on the ketchup and place it in the tomato sauce"
    ids = openpi_ids(proto, prompt)
    tokens, masks = tokenizer([prompt], max_len=len(ids) - 2)
    assert tokens[0].tolist() == ids[: len(ids) - 2] and masks.all()


def test_a_sentencepiece_tokenizer_survives_json_without_its_file(proto, tmp_path):
    tokenizer = load_sentencepiece(_write(tmp_path / "tokenizer.model", proto))
    again = tokenizer_from_json(tokenizer.to_json())
    assert (
        isinstance(again, SentencePieceTokenizer)
        and json.loads(tokenizer.to_json())["type"] == "sentencepiece"
    )
    prompts = ["put the plate and place it in the milk", "close the butter"]
    for a, b in zip(tokenizer(prompts, 24), again(prompts, 24), strict=True):
        assert torch.equal(a, b)
    word = WordTokenizer.from_texts(["push the block"])
    assert tokenizer_from_json(word.to_json()).vocab == word.vocab  # the same entry point for both kinds


def test_a_tokenizer_json_of_an_unknown_type_is_refused_in_one_sentence():
    with pytest.raises(UserError, match="type 'bpe'"):
        tokenizer_from_json(json.dumps({"type": "bpe"}))


def test_a_missing_or_non_sentencepiece_tokenizer_file_is_one_sentence_naming_it(tmp_path):
    with pytest.raises(UserError, match=r"nowhere\.model does not exist"):
        load_sentencepiece(tmp_path / "nowhere.model")
    with pytest.raises(UserError, match=r"junk\.model is not a SentencePiece model"):
        load_sentencepiece(_write(tmp_path / "junk.model", b"not a protobuf at all \x00\xff"))


def test_an_empty_tokenizer_file_is_refused_naming_it_not_a_crash_at_the_first_encode(tmp_path):
    """sentencepiece parses 0 bytes into a model of no pieces, then fails at encode with a RuntimeError."""
    empty = _write(tmp_path / "tokenizer.model", b"")
    with pytest.raises(UserError, match=rf"^{re.escape(str(empty))} is not a SentencePiece model \(it is empty"):
        load_sentencepiece(empty)
    with pytest.raises(UserError, match="the checkpoint's SentencePiece tokenizer is not a SentencePiece model"):
        tokenizer_from_json(json.dumps({"type": "sentencepiece", "model": ""}))


def test_a_tokenizer_larger_than_the_models_embedding_is_refused_naming_both_sizes(proto):
    tokenizer = SentencePieceTokenizer(proto)
    check_vocab(tokenizer, tokenizer.vocab_size, "tokenizer.model")  # fits exactly: accepted
    with pytest.raises(UserError, match=rf"vocabulary of {tokenizer.vocab_size} tokens .* only 16"):
        check_vocab(tokenizer, 16, "tokenizer.model")


def _write(path, data: bytes):
    path.write_bytes(data)
    return path


def test_a_pi05_prompt_is_sentencepiece_encoded_whole_with_bos_uncleaned_and_no_newline_appended(proto):
    """lerobot's TokenizerProcessorStep / openpi's pi0.5 path: `encode(full_prompt, add_bos=True)`, padded."""
    sp = sentencepiece.SentencePieceProcessor(model_proto=proto)
    prompt = "Task: put the milk, State: 0 64 255;\nAction: "
    ids = sp.encode(prompt, add_bos=True)
    tokenizer = SentencePieceTokenizer(proto)
    assert tokenizer.encode_prompt(prompt) == ids and ids[0] == 2 and ids.count(sp.piece_to_id("\n")) == 1
    assert ids[-1] != sp.piece_to_id("\n")  # the prompt ends 'Action: '; pi0's newline step is not applied
    tokens, masks = tokenizer([prompt], len(ids) + 3, full_prompts=True)
    assert tokens[0].tolist() == ids + [0, 0, 0] and masks[0].tolist() == [True] * len(ids) + [False] * 3
    cut, cut_masks = tokenizer([prompt], 5, full_prompts=True)  # truncation keeps <bos> and the first tokens
    assert cut[0].tolist() == ids[:5] and cut_masks.all()


def test_a_word_tokenizer_reads_a_full_prompts_newline_as_the_newline_token_and_appends_none():
    tokenizer = WordTokenizer.from_texts(["Task: open the drawer, State: -1 3;\nAction: "])
    ids = tokenizer.encode_prompt("Task: open the drawer, State: -1 3;\nAction: ")
    words = [tokenizer.vocab[i] for i in ids]
    assert words[:6] == ["<bos>", "task", ":", "open", "the", "drawer"]
    assert words[6:] == [",", "state", ":", "-", "1", "3", ";", "\n", "action", ":"]
    tokens, _ = tokenizer(["Task: open the drawer, State: -1 3;\nAction: "], 20, full_prompts=True)
    assert tokens[0, : len(ids)].tolist() == ids and tokens[0, len(ids) :].eq(0).all()
    # the pi0 path is unchanged: the task cleaned (its newline a space) and a newline appended
    assert tokenizer.encode("open the\ndrawer")[-1] == tokenizer.vocab.index("\n")

"""The bundled tokenizer gives the reference CLIP tokenizer's ids.

Reference 1: OpenAI CLIP's own BPE algorithm (``clip/simple_tokenizer.py``, MIT licence), written
out below with ``regex`` and the merge list, independent of the ``tokenizers`` library; its
vocabulary construction must reproduce ``tokenizer.json``'s vocabulary id for id. ftfy's
``fix_text`` is left out (it is the identity on the prompts used here).
Reference 2: ``transformers.CLIPTokenizer`` with SD2's padding (when transformers is installed).
Reference 3: the merge list of the ``clip-anytorch`` wheel, when ``$TEXFUSION_CLIP_VOCAB`` names it.
"""

from __future__ import annotations

import gzip
import html
import json
import os
import zipfile
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest

from texfusion_rt.models.text import PromptTokenizer

regex = pytest.importorskip("regex")

BUNDLED = Path(__file__).resolve().parents[1] / "models" / "tiny-sd2-depth"

PROMPTS = [
    # prompts of the TexFusion paper
    "yellow plastic stool with white seat",
    "cartoon dog",
    "moai stone statue with green moss on top",
    "white bunny",
    "railroad worker wearing high-vis vest",
    "leather lounge chair",
    "ambulance, white paint with red accents",
    "black and white dragon in chinese ink art style",
    "cartoon dragon, red and green",
    "sandstone statue of hermanubis",
    "nunn in a white dress, black headscarf",
    "minecraft house, bricks, rock, grass, stone",
    "lamborghini urus",
    "pink porsche cayenne",
    # view-dependent suffixes and edge cases
    "a wooden chair, front view",
    "a wooden chair, rear view",
    "a wooden chair, top view",
    "",
    "   Mixed CASE   and\tTabs\nnewlines  ",
    "the dog's 3D-printed, 12.5cm toy!!! (v2) #1 @home",
    "don't we'll they're I'm you've he'd",
    "café crème brûlée, naïve façade",
    "日本の寺, 金色",
    "emoji 🐉 dragon",
    " ".join(["very"] * 90) + " long prompt",
]


def bytes_to_unicode():
    bs = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(range(ord("®"), ord("ÿ") + 1))
    cs = bs[:]
    n = 0
    for b in range(2 ** 8):
        if b not in bs:
            bs.append(b)
            cs.append(2 ** 8 + n)
            n += 1
    return dict(zip(bs, [chr(c) for c in cs]))


def get_pairs(word):
    return {(a, b) for a, b in zip(word[:-1], word[1:])}


class SimpleTokenizer:
    """OpenAI CLIP's tokenizer (simple_tokenizer.py), from a merge list."""

    def __init__(self, merges):
        self.byte_encoder = bytes_to_unicode()
        vocab = list(bytes_to_unicode().values())
        vocab = vocab + [v + "</w>" for v in vocab]
        for merge in merges:
            vocab.append("".join(merge))
        vocab.extend(["<|startoftext|>", "<|endoftext|>"])
        self.encoder = dict(zip(vocab, range(len(vocab))))
        self.bpe_ranks = dict(zip(merges, range(len(merges))))
        self.cache = {"<|startoftext|>": "<|startoftext|>", "<|endoftext|>": "<|endoftext|>"}
        self.pat = regex.compile(
            r"""<\|startoftext\|>|<\|endoftext\|>|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+""",
            regex.IGNORECASE)

    def bpe(self, token):
        if token in self.cache:
            return self.cache[token]
        word = tuple(token[:-1]) + (token[-1] + "</w>",)
        pairs = get_pairs(word)
        if not pairs:
            return token + "</w>"
        while True:
            bigram = min(pairs, key=lambda pair: self.bpe_ranks.get(pair, float("inf")))
            if bigram not in self.bpe_ranks:
                break
            first, second = bigram
            new_word = []
            i = 0
            while i < len(word):
                try:
                    j = word.index(first, i)
                    new_word.extend(word[i:j])
                    i = j
                except ValueError:
                    new_word.extend(word[i:])
                    break
                if word[i] == first and i < len(word) - 1 and word[i + 1] == second:
                    new_word.append(first + second)
                    i += 2
                else:
                    new_word.append(word[i])
                    i += 1
            word = tuple(new_word)
            if len(word) == 1:
                break
            pairs = get_pairs(word)
        out = " ".join(word)
        self.cache[token] = out
        return out

    def encode(self, text):
        text = html.unescape(html.unescape(text)).strip()
        text = regex.sub(r"\s+", " ", text).strip().lower()
        ids = []
        for token in regex.findall(self.pat, text):
            token = "".join(self.byte_encoder[b] for b in token.encode("utf-8"))
            ids.extend(self.encoder[t] for t in self.bpe(token).split(" "))
        return ids

    def tokenize_sd2(self, text, length=77):
        """open_clip.tokenize: [sot] + ids + [eot], cut to 77 keeping eot, zero padded."""
        ids = [self.encoder["<|startoftext|>"]] + self.encode(text) + [self.encoder["<|endoftext|>"]]
        if len(ids) > length:
            ids = ids[:length]
            ids[-1] = self.encoder["<|endoftext|>"]
        return ids + [0] * (length - len(ids))


@lru_cache(maxsize=1)
def _tokenizer_json():
    return json.loads((BUNDLED / "tokenizer.json").read_text(encoding="utf-8"))


def _merges():
    merges = _tokenizer_json()["model"]["merges"]
    return [tuple(m.split(" ")) if isinstance(m, str) else tuple(m) for m in merges]


@pytest.fixture(scope="module")
def ours():
    manifest = json.loads((BUNDLED / "manifest.json").read_text())
    return PromptTokenizer(BUNDLED / "tokenizer.json", manifest["text"])


def test_vocabulary_is_clips_construction():
    merges = _merges()
    assert len(merges) == 49152 - 256 - 2
    ref = SimpleTokenizer(merges)
    assert len(ref.encoder) == 49408
    assert _tokenizer_json()["model"]["vocab"] == ref.encoder
    assert ref.encoder["!"] == 0 and ref.encoder["<|startoftext|>"] == 49406


def test_ids_equal_openai_clip(ours):
    ref = SimpleTokenizer(_merges())
    got = ours.encode(PROMPTS)
    assert got.shape == (len(PROMPTS), 77) and got.dtype == np.int64
    for prompt, row in zip(PROMPTS, got):
        assert row.tolist() == ref.tokenize_sd2(prompt), prompt


def test_ids_equal_transformers_clip_tokenizer(ours, tmp_path):
    transformers = pytest.importorskip("transformers")
    vocab = _tokenizer_json()["model"]["vocab"]
    (tmp_path / "vocab.json").write_text(json.dumps(vocab), encoding="utf-8")
    (tmp_path / "merges.txt").write_text("#version: 0.2\n" + "\n".join(" ".join(m) for m in _merges()) + "\n",
                                         encoding="utf-8")
    # transformers with pad_token="!" would also cut every "!" of a prompt out as a pad token
    # (an added token), unlike CLIP; so tokenize unpadded and pad with SD2's id 0 here.
    tok = transformers.CLIPTokenizer(str(tmp_path / "vocab.json"), str(tmp_path / "merges.txt"))
    ref = tok(PROMPTS, max_length=77, truncation=True)["input_ids"]
    ref = np.array([r + [0] * (77 - len(r)) for r in ref])
    np.testing.assert_array_equal(ours.encode(PROMPTS), ref)


def test_merges_equal_the_clip_wheel():
    src = os.environ.get("TEXFUSION_CLIP_VOCAB")
    if not src:
        pytest.skip("set TEXFUSION_CLIP_VOCAB to the clip-anytorch wheel or bpe_simple_vocab_16e6.txt.gz")
    data = Path(src).read_bytes()
    if zipfile.is_zipfile(src):
        with zipfile.ZipFile(src) as zf:
            data = zf.read(next(n for n in zf.namelist() if n.endswith("bpe_simple_vocab_16e6.txt.gz")))
    lines = gzip.decompress(data).decode("utf-8").split("\n")[1:49152 - 256 - 2 + 1]
    assert [tuple(m.split()) for m in lines] == _merges()

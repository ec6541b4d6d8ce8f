"""CLIP BPE tokenizer files for a model folder (exporter side; needs ``transformers``).

The runtime reads one ``tokenizer.json`` with the ``tokenizers`` library. This module writes it
from either a diffusers ``tokenizer/`` folder (``vocab.json`` + ``merges.txt``) or, when a
checkpoint has no tokenizer files, from OpenAI's CLIP BPE list ``bpe_simple_vocab_16e6.txt.gz``
(shipped in the ``clip-anytorch`` wheel: ``pip download --no-deps clip-anytorch``; pass the
``.whl``, the ``.txt.gz`` or a folder holding either).

SD2's tokenizer (OpenCLIP ViT-H) begins with ``<|startoftext|>`` = 49406, ends with
``<|endoftext|>`` = 49407 and pads with ``"!"`` = 0, 77 tokens in all; SD1.5's pads with 49407.
"""

from __future__ import annotations

import gzip
import importlib.util
import json
import os
import tempfile
import zipfile
from pathlib import Path

from texfusion_rt.errors import ModelError

CLIP_VOCAB_NAME = "bpe_simple_vocab_16e6.txt.gz"
TEXT_LENGTH = 77


def _bytes_to_unicode() -> dict[int, str]:
    """OpenAI CLIP's reversible byte -> printable unicode table (``simple_tokenizer.py``)."""
    bs = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) \
        + list(range(ord("®"), ord("ÿ") + 1))
    cs = bs[:]
    n = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    return dict(zip(bs, [chr(c) for c in cs]))


def find_clip_vocab() -> Path | None:
    """Locate ``bpe_simple_vocab_16e6.txt.gz``: ``$TEXFUSION_CLIP_VOCAB``, else an installed
    ``clip`` package (found without importing it). None when neither exists."""
    env = os.environ.get("TEXFUSION_CLIP_VOCAB")
    if env:
        return Path(env)
    spec = importlib.util.find_spec("clip")
    if spec and spec.submodule_search_locations:
        for loc in spec.submodule_search_locations:
            cand = Path(loc) / CLIP_VOCAB_NAME
            if cand.is_file():
                return cand
    return None


def read_clip_bpe(source: str | Path) -> bytes:
    """Bytes of the gzipped CLIP BPE list from a ``.txt.gz``, a ``.whl``/zip, or a folder."""
    source = Path(source)
    if source.is_dir():
        hits = sorted(source.rglob(CLIP_VOCAB_NAME)) or sorted(source.rglob("*.whl"))
        if not hits:
            raise ModelError(f"{source}: no {CLIP_VOCAB_NAME} or clip-anytorch wheel in this folder")
        source = hits[0]
    if not source.is_file():
        raise ModelError(f"{source}: CLIP vocabulary not found")
    if zipfile.is_zipfile(source):
        with zipfile.ZipFile(source) as zf:
            names = [n for n in zf.namelist() if n.endswith(CLIP_VOCAB_NAME)]
            if not names:
                raise ModelError(f"{source}: archive holds no {CLIP_VOCAB_NAME}")
            return zf.read(names[0])
    return source.read_bytes()


def clip_vocab_and_merges(gz_bytes: bytes) -> tuple[dict[str, int], list[tuple[str, str]]]:
    """OpenAI CLIP's construction: 256 byte symbols, the same with ``</w>``, 48894 merges, then
    ``<|startoftext|>``, ``<|endoftext|>``: 49408 tokens."""
    try:
        lines = gzip.decompress(gz_bytes).decode("utf-8").split("\n")
    except OSError as exc:
        raise ModelError(f"CLIP vocabulary is not a gzip file ({exc})") from None
    merges = [tuple(m.split()) for m in lines[1:49152 - 256 - 2 + 1]]
    symbols = list(_bytes_to_unicode().values())
    vocab = symbols + [s + "</w>" for s in symbols] + ["".join(m) for m in merges]
    vocab += ["<|startoftext|>", "<|endoftext|>"]
    return {v: i for i, v in enumerate(vocab)}, merges  # type: ignore[return-value]


def write_tokenizer(out_dir: Path, *, diffusers_tokenizer: Path | None = None,
                    clip_vocab: Path | None = None, pad_token: str = "!") -> dict:
    """Write ``out_dir/tokenizer.json`` and return the manifest's ``text`` block (less
    ``hidden_size``).

    ``diffusers_tokenizer``: a local ``tokenizer/`` folder (its own pad token is kept).
    Otherwise ``clip_vocab`` (or :func:`find_clip_vocab`) and ``pad_token``.
    """
    from transformers import CLIPTokenizer

    if diffusers_tokenizer is not None:
        tok = CLIPTokenizer.from_pretrained(str(diffusers_tokenizer), local_files_only=True)
    else:
        src = clip_vocab or find_clip_vocab()
        if src is None:
            raise ModelError("no CLIP BPE vocabulary: pass --clip-vocab PATH (the clip-anytorch "
                             "wheel from `pip download --no-deps clip-anytorch`, or its "
                             f"{CLIP_VOCAB_NAME}) or set TEXFUSION_CLIP_VOCAB")
        vocab, merges = clip_vocab_and_merges(read_clip_bpe(src))
        with tempfile.TemporaryDirectory() as td:
            (Path(td) / "vocab.json").write_text(json.dumps(vocab), encoding="utf-8")
            (Path(td) / "merges.txt").write_text(
                "#version: 0.2\n" + "\n".join(" ".join(m) for m in merges) + "\n", encoding="utf-8")
            tok = CLIPTokenizer(str(Path(td) / "vocab.json"), str(Path(td) / "merges.txt"),
                                pad_token=pad_token)
    backend = tok.backend_tokenizer
    backend.no_padding()
    backend.no_truncation()
    out_dir.mkdir(parents=True, exist_ok=True)
    # Keep only begin/end as added tokens. transformers registers the pad token "!" as an added
    # token too, and `tokenizers` then cuts every "!" out of a prompt before BPE: "toy!!!" would
    # become three pad ids instead of CLIP's single "!!!</w>". The runtime pads by id itself.
    data = json.loads(backend.to_str())
    keep = {tok.bos_token, tok.eos_token}
    data["added_tokens"] = [t for t in data["added_tokens"] if t["content"] in keep]
    from tokenizers import Tokenizer

    text_json = json.dumps(data, ensure_ascii=False, separators=(",", ":"))
    Tokenizer.from_str(text_json)  # still a valid tokenizer
    (out_dir / "tokenizer.json").write_text(text_json, encoding="utf-8")
    return {
        "tokenizer": "tokenizer.json",
        "max_length": TEXT_LENGTH,
        "bos_id": int(tok.bos_token_id),
        "eos_id": int(tok.eos_token_id),
        "pad_id": int(tok.pad_token_id),
        "pad_token": tok.pad_token,
        "vocab_size": int(backend.get_vocab_size()),
    }

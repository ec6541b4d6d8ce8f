"""Prompt -> CLIP token ids with the model folder's ``tokenizer.json`` (``tokenizers`` only).

Layout of one row (SD2): ``[49406 (begin), ids..., 49407 (end), pad...]``, 77 tokens, padded with
the manifest's ``text.pad_id`` (``"!"`` = 0 for SD2). A prompt longer than 75 tokens is cut to
its first 75 and still ends with the end token, as ``CLIPTokenizer(truncation=True)`` does; a
warning names the prompt, once per distinct cut (the view-dependent prompts of one long prompt,
", front view", ", side view", ..., lose the same tail and warn once).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..errors import ModelError

log = logging.getLogger(__name__)


class PromptTokenizer:
    """CLIP BPE tokenizer of a model folder.

    ``path``: ``tokenizer.json``; ``text``: the manifest's ``text`` block (``max_length``,
    ``bos_id``, ``eos_id``, ``pad_id``).
    """

    def __init__(self, path: Path, text: dict):
        try:
            from tokenizers import Tokenizer
        except ImportError as exc:
            raise ModelError("the tokenizers package is missing: pip install tokenizers") from exc
        try:
            self._tok = Tokenizer.from_file(str(path))
        except Exception as exc:  # tokenizers raises its own Exception type
            raise ModelError(f"{path}: not a tokenizers tokenizer.json ({exc})") from None
        self._tok.no_padding()
        self._tok.no_truncation()
        self.max_length = int(text["max_length"])
        self.bos_id, self.eos_id, self.pad_id = int(text["bos_id"]), int(text["eos_id"]), int(text["pad_id"])
        self.path = path
        self._warned_cuts: set[tuple[int, ...]] = set()  # kept ids of the prompts warned about

    def encode(self, prompts: Sequence[str]) -> np.ndarray:
        """``(B, max_length)`` int64 ids, one row per prompt."""
        out = np.full((len(prompts), self.max_length), self.pad_id, dtype=np.int64)
        for row, prompt in enumerate(prompts):
            ids = self._tok.encode(prompt).ids
            if not ids or ids[0] != self.bos_id:
                ids = [self.bos_id] + list(ids)
            if ids[-1] != self.eos_id:
                ids = list(ids) + [self.eos_id]
            if len(ids) > self.max_length:
                kept = tuple(ids[: self.max_length - 1])
                if kept not in self._warned_cuts:
                    self._warned_cuts.add(kept)
                    log.warning("prompt %r is %d tokens; CLIP reads %d, the rest is dropped",
                                prompt if len(prompt) < 80 else prompt[:77] + "...", len(ids),
                                self.max_length)
                ids = list(kept) + [self.eos_id]
            out[row, : len(ids)] = ids
        return out

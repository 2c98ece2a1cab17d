"""Word-level tokenizer of the small backbone (deterministic, every special token included).

Text is split into special tokens (``<...>`` strings of the vocabulary), runs of letters, single
digits and single punctuation marks; whitespace is dropped. Digits are single tokens so every
number can be written. Unknown pieces map to ``<unk>``.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable
from pathlib import Path

from anchortools.dataset.prompts import ANCHOR_CONTROL_TOKEN, anchor_token, special_tokens

__all__ = ["PAD", "UNK", "Tokenizer", "build_tokenizer", "load_tokenizer"]

PAD = "<pad>"
UNK = "<unk>"
_PIECES = re.compile(r"<[A-Za-z_0-9]+>|[A-Za-z]+|\d|[^\sA-Za-z\d]")
_FILE = "tokenizer.json"


class Tokenizer:
    """Vocabulary lookup; ids are positions in ``vocab`` (``<pad>`` = 0, ``<unk>`` = 1)."""

    def __init__(self, vocab: list[str], num_anchors: int) -> None:
        if vocab[:2] != [PAD, UNK]:
            raise ValueError("vocab must start with <pad>, <unk>")
        if len(set(vocab)) != len(vocab):
            raise ValueError("vocab has duplicate entries")
        self.vocab = list(vocab)
        self.num_anchors = int(num_anchors)
        self._ids = {t: i for i, t in enumerate(self.vocab)}
        missing = [t for t in special_tokens(self.num_anchors) if t not in self._ids]
        if missing:
            raise ValueError(f"vocab lacks special tokens {missing[:3]}...")
        self.pad_id = 0
        self.unk_id = 1

    @property
    def vocab_size(self) -> int:
        """Number of ids."""
        return len(self.vocab)

    def token_id(self, token: str) -> int:
        """Id of one vocabulary entry (``KeyError`` if absent)."""
        return self._ids[token]

    @property
    def anchor_ids(self) -> list[int]:
        """Ids of ``<anchor_0>`` .. ``<anchor_{K-1}>``, in anchor order."""
        return [self._ids[anchor_token(k)] for k in range(self.num_anchors)]

    @property
    def control_id(self) -> int:
        """Id of the ``<ANCHOR>`` control token."""
        return self._ids[ANCHOR_CONTROL_TOKEN]

    def pieces(self, text: str) -> list[str]:
        """The text split into pieces (before the vocabulary lookup)."""
        return _PIECES.findall(text)

    def encode(self, text: str) -> list[int]:
        """Token ids of ``text``."""
        return [self._ids.get(p, self.unk_id) for p in self.pieces(text)]

    def decode(self, ids: Iterable[int]) -> str:
        """Pieces joined by spaces (the split is not invertible)."""
        return " ".join(self.vocab[int(i)] for i in ids)

    def save(self, path: str | Path) -> Path:
        """Write ``tokenizer.json`` (``path`` a folder) or ``path`` itself (a ``.json`` file)."""
        p = _file(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps({"num_anchors": self.num_anchors, "vocab": self.vocab}))
        return p


def _file(path: str | Path) -> Path:
    p = Path(path)
    return p if p.suffix == ".json" else p / _FILE


def build_tokenizer(prompts: list[str], num_anchors: int) -> Tokenizer:
    """Vocabulary of every piece in ``prompts`` (pass prompts and answers), sorted, after the
    special tokens, the digits and ASCII punctuation; the same texts give the same ids."""
    words: set[str] = set()
    for text in prompts:
        words.update(_PIECES.findall(text))
    base = [PAD, UNK, *special_tokens(num_anchors)]
    extra = [str(d) for d in range(10)] + list("!\"#$%&'()*+,-./:;=?@[\\]^_`{|}~")
    seen = set(base)
    vocab = list(base)
    for w in [*extra, *sorted(words)]:
        if w not in seen:
            seen.add(w)
            vocab.append(w)
    return Tokenizer(vocab, num_anchors)


def load_tokenizer(path: str | Path) -> Tokenizer:
    """Read what :meth:`Tokenizer.save` wrote (a folder or the ``.json`` file)."""
    from anchortools.errors import InputError
    from anchortools.store import read_json

    f = _file(path)
    d = read_json(f, versioned=False)
    vocab, k = d.get("vocab"), d.get("num_anchors")
    if not isinstance(vocab, list) or not all(isinstance(w, str) for w in vocab):
        raise InputError(f, "tokenizer has no 'vocab' list of strings")
    if not isinstance(k, int) or isinstance(k, bool) or k < 1:
        raise InputError(f, f"tokenizer num_anchors must be a positive integer, got {k!r}")
    try:
        return Tokenizer(vocab, k)
    except (ValueError, KeyError, IndexError) as err:
        raise InputError(f, f"malformed tokenizer: {err}") from None

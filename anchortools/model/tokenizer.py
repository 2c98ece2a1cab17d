"""Word-level tokenizer of the small backbone (deterministic, every special token included).

Text is split into special tokens (``<...>`` strings of the vocabulary), runs of letters, single
digits and single punctuation marks; whitespace is dropped. Digits are single tokens so every
number can be written. Unknown pieces map to ``<unk>``.

The same tokenizer in the Hugging Face ``tokenizers`` library (:meth:`Tokenizer.to_tokenizers`)
is a ``WordLevel`` model over the vocabulary, the pre-tokenizer ``Sequence(Split(whitespace,
removed), Split(pieces, isolated))`` with :data:`PIECES` and :data:`GAPS` as its patterns, no
normaliser, post-processor or decoder, and the special tokens (``<pad>``, ``<unk>``,
``prompts.special_tokens(K)``) as added special tokens; it gives the ids :meth:`Tokenizer.encode`
gives for every text (tested over every code point). :meth:`Tokenizer.save` writes it in that
library's format, so ``tokenizers.Tokenizer.from_file(RUN/tokenizer.json)`` and
``transformers.PreTrainedTokenizerFast(tokenizer_file=RUN/tokenizer.json)`` load a run's
tokenizer. The plain ``{"num_anchors", "vocab"}`` file of runs before format 2 is refused with one
line (those runs are refused as a whole anyway: retrain).
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from anchortools.dataset.prompts import ANCHOR_CONTROL_TOKEN, anchor_token, special_tokens

if TYPE_CHECKING:
    import tokenizers

__all__ = ["GAPS", "PAD", "PIECES", "UNK", "Tokenizer", "build_tokenizer", "load_tokenizer"]

PAD = "<pad>"
UNK = "<unk>"
#: The pieces of a text (Python ``re`` and the ``tokenizers`` library's Oniguruma read it alike:
#: ``\x1c-\x1f`` are whitespace to Python's ``\s`` only, so they are spelled out).
PIECES = r"<[A-Za-z_0-9]+>|[A-Za-z]+|\d|[^\s\x1c-\x1fA-Za-z\d]"
#: What separates pieces and is dropped (the ``tokenizers`` pre-tokenizer's first split).
GAPS = r"[\s\x1c-\x1f]+"
_PIECES = re.compile(PIECES)
_ANCHOR = re.compile(r"<anchor_(\d+)>")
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

    @property
    def special_tokens(self) -> list[str]:
        """``<pad>``, ``<unk>`` and ``prompts.special_tokens(K)`` (the added special tokens of
        :meth:`to_tokenizers`)."""
        return [PAD, UNK, *special_tokens(self.num_anchors)]

    def pieces(self, text: str) -> list[str]:
        """The text split into pieces (before the vocabulary lookup)."""
        return _PIECES.findall(text)

    def encode(self, text: str) -> list[int]:
        """Token ids of ``text``."""
        return [self._ids.get(p, self.unk_id) for p in self.pieces(text)]

    def decode(self, ids: Iterable[int]) -> str:
        """Pieces joined by spaces (the split is not invertible)."""
        return " ".join(self.vocab[int(i)] for i in ids)

    def to_tokenizers(self) -> tokenizers.Tokenizer:
        """This tokenizer as a ``tokenizers.Tokenizer`` (same ids for every text; padding to the
        longest of a batch with ``<pad>``)."""
        from tokenizers import AddedToken, Regex, pre_tokenizers
        from tokenizers import Tokenizer as HFTokenizer
        from tokenizers.models import WordLevel

        tok = HFTokenizer(WordLevel(dict(self._ids), unk_token=UNK))
        tok.pre_tokenizer = pre_tokenizers.Sequence([
            pre_tokenizers.Split(Regex(GAPS), behavior="removed"),
            pre_tokenizers.Split(Regex(PIECES), behavior="isolated"),
        ])
        tok.add_special_tokens([AddedToken(t, special=True, normalized=False)
                                for t in self.special_tokens])
        tok.enable_padding(pad_id=self.pad_id, pad_token=PAD)
        return tok

    def save(self, path: str | Path) -> Path:
        """Write ``tokenizer.json`` (``path`` a folder) or ``path`` itself (a ``.json`` file) in
        the ``tokenizers`` library's format (:meth:`to_tokenizers`)."""
        p = _file(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(self.to_tokenizers().to_str(pretty=True) + "\n")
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


def load_tokenizer(path: str | Path, num_anchors: int | None = None) -> Tokenizer:
    """Read what :meth:`Tokenizer.save` wrote (a folder or the ``.json`` file), in the
    ``tokenizers`` format. ``num_anchors`` (the run's model's K), when given, must be the file's.

    Raises:
        InputError: unreadable, not a tokenizer this package writes, or another K.
    """
    from anchortools.errors import InputError
    from anchortools.store import read_json

    f = _file(path)
    d = read_json(f, versioned=False)
    if "model" in d:
        vocab, k = _from_tokenizers_json(f, d)
    elif "vocab" in d and "num_anchors" in d:
        raise InputError(f, "the vocabulary file of a run written before format 2, which this "
                            "version does not read; retrain the run")
    else:
        raise InputError(f, "not a tokenizer file (not the tokenizers format); retrain the run")
    if num_anchors is not None and k != num_anchors:
        raise InputError(f, f"tokenizer has {k} anchor tokens, the run's model {num_anchors}")
    try:
        return Tokenizer(vocab, k)
    except (ValueError, KeyError, IndexError) as err:
        raise InputError(f, f"malformed tokenizer: {err}") from None


def _from_tokenizers_json(f: Path, d: dict[str, Any]) -> tuple[list[str], int]:
    """Vocabulary (in id order) and K of a ``tokenizers`` file, checked to be the tokenizer
    :meth:`Tokenizer.to_tokenizers` builds (else its ids would not be :meth:`Tokenizer.encode`'s).
    """
    from anchortools.errors import InputError

    def bad(what: str) -> InputError:
        return InputError(f, f"not the small backbone's tokenizer: {what}; retrain the run")

    model = d.get("model")
    if not isinstance(model, dict) or model.get("type") != "WordLevel":
        raise bad(f"model type {_get(model, 'type')!r}, expected 'WordLevel'")
    if model.get("unk_token") != UNK:
        raise bad(f"unk_token {model.get('unk_token')!r}, expected {UNK!r}")
    words = model.get("vocab")
    if not isinstance(words, dict) or not all(
            isinstance(w, str) and isinstance(i, int) and not isinstance(i, bool)
            for w, i in words.items()):
        raise bad("model.vocab is not an object of token ids")
    if sorted(words.values()) != list(range(len(words))):
        raise bad("model.vocab ids are not 0 .. n-1, each once")
    for key in ("normalizer", "post_processor", "decoder"):
        if d.get(key) is not None:
            raise bad(f"it has a {key}")
    if _splits(d.get("pre_tokenizer")) != [(GAPS, "Removed"), (PIECES, "Isolated")]:
        raise bad("another pre_tokenizer")
    added = d.get("added_tokens")
    if not isinstance(added, list) or not all(isinstance(a, dict) for a in added):
        raise bad("added_tokens is not a list of objects")
    anchors = sorted(int(m.group(1)) for a in added
                     if isinstance(a.get("content"), str)
                     and (m := _ANCHOR.fullmatch(a["content"])) is not None)
    if not anchors or anchors != list(range(len(anchors))):
        raise bad("its anchor tokens are not <anchor_0> .. <anchor_{K-1}>")
    vocab = sorted(words, key=words.__getitem__)
    specials = [PAD, UNK, *special_tokens(len(anchors))]
    have = {(a.get("content"), a.get("id")) for a in added if a.get("special") is True}
    if not {(t, words.get(t)) for t in specials} <= have:
        raise bad("its added special tokens are not <pad>, <unk> and the dataset's tokens")
    return vocab, len(anchors)


def _get(d: object, key: str) -> object:
    return d.get(key) if isinstance(d, dict) else None


def _splits(pre: object) -> list[tuple[object, object]] | None:
    """``[(regex, behavior), ...]`` of a ``Sequence`` of ``Split`` pre-tokenizers (None if
    ``pre`` is another pre-tokenizer)."""
    if _get(pre, "type") != "Sequence":
        return None
    steps = _get(pre, "pretokenizers")
    if not isinstance(steps, list):
        return None
    out: list[tuple[object, object]] = []
    for s in steps:
        if _get(s, "type") != "Split" or _get(s, "invert") not in (None, False):
            return None
        out.append((_get(_get(s, "pattern"), "Regex"), _get(s, "behavior")))
    return out

"""The small backbone's ``RUN/tokenizer.json`` is a Hugging Face ``tokenizers`` file: the library
(and ``transformers``) load it and give our tokenizer's ids for every text; runs written before
(the plain ``{"num_anchors", "vocab"}`` file) are refused in one line."""

from __future__ import annotations

import json
import random
import re
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import tokenizers
import torch

from anchortools.dataset.build import make_dataset
from anchortools.dataset.prompts import anchor_suffix, special_tokens
from anchortools.errors import InputError
from anchortools.model.run import load_run
from anchortools.model.tokenizer import Tokenizer, build_tokenizer, load_tokenizer
from anchortools.testing.stores import write_synthetic_codebook, write_synthetic_stores
from anchortools.train.config import TrainConfig
from anchortools.train.loop import train

pytestmark = pytest.mark.usefixtures("one_torch_thread")

K = 12
TINY = {"hidden": 32, "layers": 1, "heads": 2, "darf_layers": 1, "top_m": 4,
        "max_prompt_tokens": 48}
#: Texts no dataset prompt has: unknown words, unknown ``<...>`` pieces, tokens glued together,
#: digits, non-ASCII letters and digits, every kind of whitespace (``\x1c`` is one to Python).
ODD = ["zebra crossing 987", "<weird> <anchor_3><ANCHOR><<TARGET_POINT>>", "x<anchor_11>y_z",
       "<anchor_12> <anchor_3_x> <ANCHOR >", "Straße ٣٤ 𝟗 ½ é", "a\x1cb\x1fc\u3000d\u200be\x85f",
       "", "   ", "<>", "<_>", "speed:5.3m/s.", "\t<SAFETY>\n<INSTRUCTION_FOLLOWING>"]


def _texts(ds: Path) -> dict[str, list[str]]:
    out = {}
    for split in ("train", "val", "test"):
        parts = sorted((ds / split).glob("*.parquet"))
        cols = [pq.read_table(p, columns=["prompt", "answer"]).to_pydict() for p in parts]
        out[split] = [str(t) for c in cols for t in [*c["prompt"], *c["answer"]]]
    return out


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> dict:
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("tokfmt")
    write_synthetic_stores(root, n_logs=3, duration_s=10.0, sample_every=4, seed=4)
    write_synthetic_codebook(root / "cb", k=K)
    make_dataset(root / "samples", root / "cb", root / "ds", logs_dir=root / "logs", seed=0)
    cfg = TrainConfig(stage1_epochs=1, stage2_epochs=1, batch_size=16, lr=3e-3,
                      model=dict(TINY))
    train(root / "ds", root / "cb", root / "run", cfg, progress=False)
    return {"run": root / "run", "texts": _texts(root / "ds")}


def test_the_runs_tokenizer_json_loads_in_tokenizers_and_gives_our_ids(setup: dict) -> None:
    run, texts = setup["run"], setup["texts"]
    ours = load_run(run).model.tokenizer
    assert isinstance(ours, Tokenizer)
    hf = tokenizers.Tokenizer.from_file(str(run / "tokenizer.json"))
    # the vocabulary is the one the train split's texts give, with the same ids
    assert ours.vocab == build_tokenizer(texts["train"], K).vocab
    assert hf.get_vocab(with_added_tokens=True) == {w: i for i, w in enumerate(ours.vocab)}
    assert hf.get_vocab_size() == ours.vocab_size
    for t in special_tokens(K):
        assert hf.token_to_id(t) == ours.token_id(t)
    assert [hf.token_to_id(f"<anchor_{k}>") for k in range(K)] == ours.anchor_ids
    every = texts["train"] + texts["val"] + texts["test"] + ODD
    assert len(texts["val"]) > 0 and any(re.search(r"<ANCHOR> <anchor_\d+>$", t) for t in every)
    ids = [ours.encode(t) for t in every]
    assert [hf.encode(t).ids for t in every] == ids
    assert [hf.encode(t).tokens for t in every] == [[ours.vocab[i] for i in x] for x in ids]
    # the ids are the pieces looked up in the vocabulary (an independent reading of the rule)
    lookup = {w: i for i, w in enumerate(ours.vocab)}
    pieces = re.compile(r"<[A-Za-z_0-9]+>|[A-Za-z]+|\d|[^\sA-Za-z\d]")
    assert ids == [[lookup.get(p, 1) for p in pieces.findall(t)] for t in every]
    assert any(1 in x for x in ids[-len(ODD):]), "the odd texts have unknown pieces"
    assert [hf.decode(x, skip_special_tokens=False) for x in ids] == [ours.decode(x) for x in ids]
    # a batch pads with <pad> (id 0) to its longest text, as the processor does
    batch = hf.encode_batch(every[:5])
    n = max(len(x) for x in ids[:5])
    assert [e.ids for e in batch] == [x + [0] * (n - len(x)) for x in ids[:5]]


def test_transformers_loads_the_file_with_the_same_ids(setup: dict) -> None:
    transformers = pytest.importorskip("transformers")
    run, texts = setup["run"], setup["texts"]
    ours = load_run(run).model.tokenizer
    fast = transformers.PreTrainedTokenizerFast(tokenizer_file=str(run / "tokenizer.json"))
    every = texts["val"] + ODD
    assert [fast(t, add_special_tokens=False)["input_ids"] for t in every] == [
        ours.encode(t) for t in every]
    assert fast(every[0])["input_ids"] == ours.encode(every[0])  # no BOS/EOS added
    assert fast.pad_token == "<pad>" and fast.pad_token_id == 0 and len(fast) == ours.vocab_size


def test_a_run_written_before_format_2_is_refused_in_one_line(setup: dict,
                                                               tmp_path: Path) -> None:
    """A run whose tokenizer.json is the old ``{"num_anchors", "vocab"}`` file (before format 2)
    is refused naming the file and what to do, not read with a guessed vocabulary."""
    old = tmp_path / "old"
    shutil.copytree(setup["run"], old)
    vocab = load_run(setup["run"]).model.tokenizer.vocab
    (old / "tokenizer.json").write_text(json.dumps({"num_anchors": K, "vocab": vocab}))
    with pytest.raises(InputError, match=r"tokenizer\.json.*before format 2.*retrain"):
        load_tokenizer(old)


def test_every_code_point_splits_alike_in_both_engines() -> None:
    """Python's ``re`` and the library's Oniguruma agree on every code point (whitespace,
    digits, letters, the rest), alone and in runs."""
    chars = "".join(chr(c) for c in range(0x110000) if not 0xD800 <= c < 0xE000)
    tok = build_tokenizer(["Current speed: 5.3 m/s."], K)
    hf = tok.to_tokenizers()
    text = chars + " " + " ".join(chars[:0x3000])
    enc = hf.encode(text)
    known = set(tok.vocab)
    assert enc.tokens == [t if t in known else "<unk>" for t in tok.pieces(text)]
    assert enc.ids == tok.encode(text)
    # pieces (not only ids): every piece seen by the pre-tokenizer is the Python one
    pre = [p for p, _ in hf.pre_tokenizer.pre_tokenize_str(text)]
    assert pre == tok.pieces(text)


def test_random_texts_get_the_same_ids() -> None:
    rng = random.Random(7)
    alphabet = ["a", "Z", "zz", "0", "7", "<", ">", "_", "<anchor_", "<ANCHOR>", "<anchor_3>",
                "<TARGET_POINT>", " ", "\t", "\n", "\x1c", "\u00a0", ".", ":", "é", "٣", "中",
                "speed", "left", "m/s", "<SAFETY>", "<pad>", "<unk>", "\u200b", "-"]
    texts = ["".join(rng.choice(alphabet) for _ in range(rng.randint(0, 30)))
             for _ in range(3000)]
    tok = build_tokenizer([*texts[:1000], anchor_suffix(3)], K)  # the rest has unknown pieces
    hf = tok.to_tokenizers()
    assert [e.ids for e in map(hf.encode, texts)] == [tok.encode(t) for t in texts]
    assert any(tok.unk_id in tok.encode(t) for t in texts[1000:])


def test_saved_file_round_trips_and_refuses_other_tokenizers(tmp_path: Path) -> None:
    tok = build_tokenizer(["Current speed: 5.3 m/s.", anchor_suffix(2)], K)
    f = tok.save(tmp_path / "run")
    assert f == tmp_path / "run" / "tokenizer.json"
    back = load_tokenizer(f, K)
    assert back.vocab == tok.vocab and back.num_anchors == K
    assert load_tokenizer(tok.save(tmp_path / "t.json")).vocab == tok.vocab
    with pytest.raises(InputError, match=f"{K} anchor tokens, the run's model 5"):
        load_tokenizer(f, 5)
    d = json.loads(f.read_text())

    def refused(change: dict, match: str) -> None:
        p = tmp_path / "bad.json"
        p.write_text(json.dumps({**d, **change}))
        with pytest.raises(InputError, match=match) as err:
            load_tokenizer(p)
        assert "\n" not in str(err.value) and str(p) in str(err.value)

    other = json.loads(tokenizers.Tokenizer(tokenizers.models.BPE()).to_str())
    refused({"pre_tokenizer": {"type": "Whitespace"}}, "another pre_tokenizer")
    refused({"model": other["model"]}, "model type 'BPE'")
    refused({"decoder": {"type": "ByteLevel"}}, "has a decoder")
    refused({"model": {**d["model"], "vocab": {"<pad>": 0, "<unk>": 2}}}, "ids are not 0")
    refused({"added_tokens": [a for a in d["added_tokens"] if a["content"] != "<anchor_4>"]},
            "anchor tokens are not")
    refused({"added_tokens": [{**a, "special": False} for a in d["added_tokens"]]},
            "added special tokens")
    p = tmp_path / "neither.json"
    p.write_text(json.dumps({"hello": 1}))
    with pytest.raises(InputError, match=r"not a tokenizer file.*retrain"):
        load_tokenizer(p)

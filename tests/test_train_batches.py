"""The trainer's batches: the split tokenised once, length buckets, the packed backbone."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, default_collate

from anchortools.dataset.build import make_dataset
from anchortools.dataset.torch_dataset import AnchorDataset
from anchortools.model.backbone import SmallBackbone, pack_tokens
from anchortools.model.config import ModelConfig
from anchortools.model.planner import AnchorVLA
from anchortools.model.processor import Processor
from anchortools.model.tokenizer import build_tokenizer
from anchortools.testing.batches import synthetic_anchors, synthetic_batch
from anchortools.testing.stores import write_synthetic_codebook, write_synthetic_stores
from anchortools.train.batches import SplitBatches, epoch_batches

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def split(tmp_path_factory: pytest.TempPathFactory) -> tuple[AnchorDataset, Processor]:
    root = tmp_path_factory.mktemp("batches")
    write_synthetic_stores(root, n_logs=4, duration_s=14.0, sample_every=4, seed=2)
    write_synthetic_codebook(root / "cb", k=16)
    make_dataset(root / "samples", root / "cb", root / "ds", logs_dir=root / "logs", seed=0)
    ds = AnchorDataset(root / "ds", "train", images=False)
    texts = [str(t) for t in ds.data["prompt"]] + [str(t) for t in ds.data["answer"]]
    tok = build_tokenizer(texts, 16)
    cfg = ModelConfig(num_anchors=16, steps=10, history_steps=4, max_agents=16,
                      agent_features=8, max_prompt_tokens=24, max_answer_tokens=6)
    return ds, Processor(tok, cfg)


def _same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        if torch.is_tensor(a[k]):
            assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
            assert torch.equal(a[k], b[k]), k
        else:
            assert list(a[k]) == list(b[k]), k


def test_cached_batches_equal_the_per_item_path(split) -> None:
    """A batch of the token table + column gather is the DataLoader's collated batch through
    the processor: every key, dtype and value (the prompts are cut at max_prompt_tokens)."""
    ds, processor = split
    sb = SplitBatches(ds, processor.table(ds.data))
    assert len(ds) > 40
    gen = torch.Generator().manual_seed(7)
    order = sb.epoch(8, gen, length_buckets=0)
    loader = DataLoader(ds, batch_size=8, shuffle=True, generator=torch.Generator().manual_seed(7))
    n = 0
    for rows, collated in zip(order, loader, strict=True):
        _same(sb.batch(rows), processor(collated))
        n += 1
    assert n == len(order) == -(-len(ds) // 8)
    rows = torch.tensor([5, 0, 3, len(ds) - 1])
    _same(sb.batch(rows), processor(default_collate([ds[int(i)] for i in rows])))
    assert int(sb.tokens.prompt_len.max()) == 24  # some prompts were cut


def test_a_batch_is_padded_to_its_own_longest_row(split) -> None:
    ds, processor = split
    sb = SplitBatches(ds, processor.table(ds.data))
    lengths = sb.tokens.lengths()
    short = torch.argsort(lengths)[:4]
    b = sb.batch(short)
    assert b["prompt_ids"].shape[1] == int(b["prompt_len"].max())
    assert b["answer_ids"].shape[1] == int(b["answer_len"].max())
    assert b["prompt_ids"].shape[1] < sb.tokens.prompt_ids.shape[1]


def test_length_buckets_cover_every_row_once_and_cut_the_padding() -> None:
    gen_lengths = torch.Generator().manual_seed(0)
    n, bs = 1003, 32
    lengths = torch.randint(5, 90, (n,), generator=gen_lengths)
    plain = epoch_batches(n, bs, torch.Generator().manual_seed(3))
    for buckets in (1, 4, 16, 100):
        got = epoch_batches(n, bs, torch.Generator().manual_seed(3), lengths, buckets)
        again = epoch_batches(n, bs, torch.Generator().manual_seed(3), lengths, buckets)
        assert [b.tolist() for b in got] == [b.tolist() for b in again]  # the seed fixes it
        assert sorted(torch.cat(got).tolist()) == list(range(n))  # every row exactly once
        assert len(got) == len(plain) == -(-n // bs)
        assert sum(len(b) < bs for b in got) == 1  # only one short batch
        pad = sum(int(lengths[b].max()) * len(b) for b in got)
        pad_plain = sum(int(lengths[b].max()) * len(b) for b in plain)
        if buckets >= 4:
            assert pad < 0.8 * pad_plain
    other = epoch_batches(n, bs, torch.Generator().manual_seed(4), lengths, 16)
    assert [b.tolist() for b in other] != [b.tolist() for b in got]
    # without buckets: the DataLoader's shuffle, batch for batch
    loader = DataLoader(list(range(n)), batch_size=bs, shuffle=True,
                        generator=torch.Generator().manual_seed(3))
    assert [b.tolist() for b in plain] == [b.tolist() for b in loader]
    assert epoch_batches(0, bs, torch.Generator(), lengths[:0], 16) == []


def test_buckets_sort_by_text_and_valid_agents(split) -> None:
    ds, processor = split
    table = processor.table(ds.data)
    with_agents = SplitBatches(ds, table, agents=True)
    agents = np.asarray(ds.data["agents_mask"], bool).sum(1)
    assert agents.max() > 0
    assert torch.equal(with_agents.lengths, table.lengths() + torch.from_numpy(agents))
    assert torch.equal(SplitBatches(ds, table).lengths, table.lengths())


def _reference(m: SmallBackbone, embeds: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The backbone as ``nn.TransformerEncoder`` computes it over the whole padded
    sequence (the implementation before tokens were packed)."""
    length = embeds.shape[1]
    x = embeds + m.positions(torch.arange(length))[None]
    causal = torch.ones(length, length, dtype=torch.bool).triu(1)
    if not bool(mask[:, 0].all()):
        eye = torch.eye(length, dtype=torch.bool)
        blocked = (causal[None] | ~mask[:, None, :]) & ~eye[None]
        x = m.encoder(x, mask=blocked.repeat_interleave(m.heads, dim=0))
    else:
        x = m.encoder(x, mask=causal, src_key_padding_mask=~mask)
    return m.norm(x)


@pytest.mark.parametrize("first_real", [True, False])
def test_packed_backbone_equals_the_full_sequence(first_real: bool) -> None:
    """Only the real tokens run through the layers; their states and the gradients they
    send back equal the whole padded sequence's; masked positions come back as 0."""
    torch.manual_seed(0)
    m = SmallBackbone(50, 32, 2, 4, 64)
    x = torch.randn(6, 40, 32, requires_grad=True)
    mask = torch.rand(6, 40) > 0.4
    mask[:, 0] = first_real
    mask[:, 3] = True
    mask[2] = True  # one row without a masked token
    a, b = _reference(m, x, mask), m(x, mask)
    assert torch.allclose(a[mask], b[mask], atol=1e-5)
    assert bool((b[~mask] == 0).all())
    ga = torch.autograd.grad(a[mask].square().sum(), x)[0]
    gb = torch.autograd.grad(b[mask].square().sum(), x)[0]
    assert torch.allclose(ga, gb, atol=1e-5)
    full = torch.ones(6, 40, dtype=torch.bool)
    assert torch.allclose(_reference(m, x, full), m(x, full), atol=1e-5)


def test_pack_tokens_keeps_each_rows_real_tokens_in_order() -> None:
    states = torch.arange(2 * 5, dtype=torch.float32).reshape(2, 5, 1)
    mask = torch.tensor([[True, False, True, False, False], [False, True, True, True, False]])
    packed, pmask = pack_tokens(states, mask)
    assert packed.shape == (2, 3, 1)
    assert pmask.tolist() == [[True, True, False], [True, True, True]]
    assert packed[0, :2, 0].tolist() == [0.0, 2.0]
    assert packed[1, :, 0].tolist() == [6.0, 7.0, 8.0]


def test_stage2_loss_with_packed_context_equals_the_padded_one() -> None:
    """DARF attends to the packed context (masked keys dropped): the same stage-2 loss and
    DARF gradients as over the padded context."""
    torch.manual_seed(0)
    anchors = synthetic_anchors(8, 6)
    batch = synthetic_batch(anchors, 8, 3, 4, noise=0.5, seed=1)
    tok = build_tokenizer(batch["prompt"] + batch["answer"], 8)
    cfg = ModelConfig(num_anchors=8, steps=6, history_steps=3, max_agents=4, agent_features=8,
                      hidden=32, heads=4, top_m=3)
    model = AnchorVLA(cfg, anchors, tok)
    b = Processor(tok, cfg)(batch)
    assert not bool(b["agents_mask"].all())  # some agent slots are empty: keys to drop
    import anchortools.model.planner as planner

    def run() -> tuple[torch.Tensor, list[torch.Tensor]]:
        model.zero_grad()
        loss, _ = model.stage2_loss(b, generator=torch.Generator().manual_seed(3))
        loss.backward()
        return loss.detach(), [p.grad.clone() for p in model.darf_parameters()
                               if p.grad is not None]

    packed_loss, packed_grads = run()
    real = planner.pack_tokens
    planner.pack_tokens = lambda s, m: (s, m)  # type: ignore[assignment]
    try:
        full_loss, full_grads = run()
    finally:
        planner.pack_tokens = real
    assert torch.allclose(packed_loss, full_loss, atol=1e-5)
    assert len(packed_grads) == len(full_grads) > 0
    for g1, g2 in zip(packed_grads, full_grads, strict=True):
        assert torch.allclose(g1, g2, atol=1e-5)


def test_train_epoch_uses_every_row_once(tmp_path: Path, split, monkeypatch) -> None:
    """The trainer's epoch order: every train row in exactly one batch (length buckets on by
    default)."""
    from anchortools.train import batches as B
    from anchortools.train.config import TrainConfig

    assert TrainConfig().length_buckets > 0
    seen: list[list[int]] = []
    real = B.SplitBatches.batch

    def spy(self, rows):
        if self.dataset.where.endswith("train"):
            seen.append(rows.tolist())
        return real(self, rows)

    monkeypatch.setattr(B.SplitBatches, "batch", spy)
    ds, _ = split
    from anchortools.train.loop import train

    root = Path(ds.where).parent
    train(root, None, tmp_path / "run",
          TrainConfig(stage1_epochs=1, stage2_epochs=0, batch_size=8, tune_inference=False,
                      calibrate_candidates=False,
                      model={"hidden": 32, "layers": 1, "heads": 2, "darf_layers": 1,
                             "top_m": 4}),
          progress=False)
    assert sorted(i for b in seen for i in b) == list(range(len(ds)))


@pytest.mark.parametrize(("decision", "reason_first"),
                         [("ar", True), ("query", True), ("ar", False), ("query", False)])
def test_encoded_sequences_are_the_rows_written_out(decision: str, reason_first: bool) -> None:
    """``_encode`` (vectorised) against each row laid out by hand: the ids under the mask,
    the query / control / last positions, the target-point slots and the LM labels."""
    torch.manual_seed(0)
    anchors = synthetic_anchors(8, 6)
    batch = synthetic_batch(anchors, 8, 3, 4, noise=0.5, seed=2)
    batch["prompt"] = [f"{p} go to <TARGET_POINT> then <TARGET_POINT> <TARGET_POINT>"
                       if i % 2 else str(p) for i, p in enumerate(batch["prompt"])]
    tok = build_tokenizer(batch["prompt"] + batch["answer"], 8)
    cfg = ModelConfig(num_anchors=8, steps=6, history_steps=3, max_agents=4, agent_features=8,
                      hidden=32, heads=4, top_m=3, decision=decision, reason_first=reason_first)
    model = AnchorVLA(cfg, anchors, tok)
    b = Processor(tok, cfg)(batch)
    prompts = [r[: int(n)] for r, n in zip(b["prompt_ids"].tolist(), b["prompt_len"].tolist(),
                                           strict=True)]
    answers = [r[: int(n)] for r, n in zip(b["answer_ids"].tolist(), b["answer_len"].tolist(),
                                           strict=True)]
    answers[0] = []  # a row without an answer
    seq = model._encode(b, answers, lm=True)
    s, ctrl = model.prefix_len, tok.control_id
    tail = ([tok.pad_id] if decision == "query" else []) + [ctrl]
    width = seq.mask.shape[1] - s
    assert width == max(len(p) + len(a) + len(tail) for p, a in zip(prompts, answers,
                                                                      strict=True))
    want_pos, want_lab = [], []
    tp = tok.token_id("<TARGET_POINT>")
    for i, (p, a) in enumerate(zip(prompts, answers, strict=True)):
        row = [*p, *a, *tail] if reason_first else [*p, *tail, *a]
        assert seq.mask[i, s:].tolist() == [True] * len(row) + [False] * (width - len(row))
        q = s + len(p) + (len(a) if reason_first else 0)
        assert int(seq.query_pos[i]) == q and int(seq.last_pos[i]) == q - 1
        assert int(seq.ctrl_pos[i]) == q + len(tail) - 1
        row0 = i * (s + width)
        if reason_first:
            for j, label in enumerate([*a, ctrl]):
                want_pos.append(row0 + s + len(p) - 1 + j)
                want_lab.append(label)
        else:
            for j in range(1, len(a)):
                want_pos.append(row0 + s + len(p) + len(tail) + j - 1)
                want_lab.append(a[j])
        # token embeddings where the row has plain tokens (not a target point, not the query)
        emb = model.backbone.embed_tokens(torch.tensor(row))
        tps = [j for j, t in enumerate(p) if t == tp]
        assert len(tps) >= (3 if i % 2 else 0)
        pts = model.scene.target_points(b)[i]
        for r, j in enumerate(tps):
            assert torch.allclose(seq.embeds[i, s + j], pts[min(r, 1)])
        plain = [j for j in range(len(row)) if j not in tps
                 and not (decision == "query" and s + j == q)]
        assert torch.allclose(seq.embeds[i, s + torch.tensor(plain)], emb[plain])
    assert seq.lm_pos.tolist() == want_pos
    assert seq.lm_labels.tolist() == want_lab

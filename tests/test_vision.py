"""The model reads images: dataset items, image tokens in the decision and DARF's context,
masked frames, the scene switch, stage-2 freezing, and ``train`` / ``eval`` / resume with
``--vision patch`` and with a tiny Hugging Face vision tower (tiny configs, CPU)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from torch.utils.data import DataLoader
from typer.testing import CliRunner

from anchortools.anchors.residuals import build_residual_stats
from anchortools.cli.main import app
from anchortools.dataset.build import make_dataset
from anchortools.dataset.torch_dataset import AnchorDataset
from anchortools.model.config import ModelConfig
from anchortools.model.planner import AnchorVLA
from anchortools.model.processor import Processor
from anchortools.model.tokenizer import build_tokenizer
from anchortools.testing.batches import synthetic_anchors, synthetic_batch
from anchortools.testing.images import add_images
from anchortools.testing.stores import write_synthetic_codebook, write_synthetic_stores

K, T, H, A = 8, 6, 3, 2
SIZE = 64  # 2 x 2 patch tokens per frame


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _model(vision="patch", scene="agents", history_frames=1, b=6, seed=3, **kw):
    torch.manual_seed(0)
    anchors = synthetic_anchors(K, T)
    batch = synthetic_batch(anchors, b, H, A, seed=seed)
    tok = build_tokenizer(batch["prompt"] + batch["answer"], K)
    cfg = ModelConfig(num_anchors=K, steps=T, history_steps=H, max_agents=A, agent_features=8,
                      hidden=32, heads=4, top_m=3, max_answer_tokens=4, vision=vision,
                      image_size=None if vision == "none" else [SIZE, SIZE],
                      history_frames=history_frames, scene=scene, **kw)
    g = torch.Generator().manual_seed(seed)
    f = 1 + history_frames
    batch["image"] = torch.randint(0, 256, (b, f, 3, SIZE, SIZE), generator=g,
                                   dtype=torch.uint8)
    batch["image_valid"] = torch.ones(b, f, dtype=torch.bool)
    model = AnchorVLA(cfg, anchors, tok)
    # DARF's velocity head starts at zero (its field ignores the context until trained): give
    # it weights so that the context can show in the velocity
    with torch.no_grad():
        for p in model.darf.vel_head[2].parameters():
            p.normal_(0, 0.1)
    return model.eval(), Processor(tok, cfg)(batch)


def _outputs(model: AnchorVLA, batch: dict) -> dict[str, torch.Tensor]:
    """Decision logits, DARF confidence and velocity for fixed candidates, noise and time."""
    with torch.no_grad():
        hidden, mask, logits = model._context(model._batch(batch))
        ego = model.ego_state(batch)
        ctx, cmask = model.darf.context(hidden, mask, ego)
        b = hidden.shape[0]
        cand = model.anchors[:3][None].expand(b, 3, T, 2)
        z = torch.randn(b, 3, T, 2, generator=torch.Generator().manual_seed(0))
        t = torch.full((b, 3), 0.5)
        off = model.anchor_offset(batch, cand)
        vel = model.darf.velocity(z, t, cand, ctx, cmask, off, ego)
        conf = model.darf.confidence(cand, ctx, cmask, off)
    assert logits is not None
    return {"logits": logits, "velocity": vel, "confidence": conf}


def _with(batch: dict, **kv) -> dict:
    return {**batch, **kv}


def test_image_tokens_come_first_and_count():
    model, batch = _model(history_frames=1)
    assert model.vision is not None and model.vision.tokens_per_frame == 4
    assert model.prefix_len == 2 * 4 + 2 + A
    tok, mask = model.image_tokens(batch)
    assert tok.shape == (6, 8, 32) and mask.shape == (6, 8) and mask.all()
    seq = model._encode(model._batch(batch), None)
    assert torch.equal(seq.embeds[:, :8], tok)  # the image tokens lead the sequence
    none, _ = _model(vision="none")
    assert none.vision is None and none.prefix_len == 2 + A


def test_patch_stem_tokens_at_224():
    from anchortools.model.vision import PatchStem

    frames = {"image": torch.zeros(1, 2, 3, 224, 224, dtype=torch.uint8)}
    for grid, n in ((4, 16), (7, 49), (8, 49)):
        stem = PatchStem(32, (224, 224), 2, grid)
        tok, mask = stem(frames)
        assert stem.tokens_per_frame == n and tok.shape == (1, 2 * n, 32) and mask.all()
    small = PatchStem(32, (64, 64), 1)
    # frames of another size are resized to the stem's
    assert small({"image": torch.zeros(1, 3, 96, 128, dtype=torch.uint8)})[0].shape == (1, 4, 32)


@pytest.mark.parametrize("vision", ["patch", "none"])
def test_the_image_reaches_the_decision_and_darf(vision):
    model, batch = _model(vision=vision)
    a = _outputs(model, batch)
    other = _with(batch, image=255 - batch["image"])
    b = _outputs(model, other)
    for k in a:
        assert torch.isfinite(a[k]).all()
        assert torch.equal(a[k], b[k]) == (vision == "none"), k


def test_masked_frames_do_not_matter_and_stay_finite():
    model, batch = _model(history_frames=1)
    valid = batch["image_valid"].clone()
    valid[0] = False  # no valid frame at all
    valid[1, 0] = False  # the history frame missing
    masked = _with(batch, image_valid=valid)
    other_img = batch["image"].clone()
    other_img[0] = 0
    other_img[1, 0] = 255 - other_img[1, 0]
    a, b = _outputs(model, masked), _outputs(model, _with(masked, image=other_img))
    for k in a:
        assert torch.isfinite(a[k]).all(), k
        assert torch.allclose(a[k], b[k], atol=1e-5), k
    # a valid frame's content does matter: row 2 changed, everything valid
    changed = batch["image"].clone()
    changed[2] = 255 - changed[2]
    c = _outputs(model, _with(masked, image=changed))
    assert not torch.allclose(a["logits"][2], c["logits"][2])
    pred = model.predict(masked, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(pred.trajectory).all()
    loss, _ = model.stage1_loss(masked)
    assert torch.isfinite(loss)


def test_no_valid_frame_and_no_scene_tokens_is_finite():
    """``scene=none`` and an invalid frame: the row starts with masked tokens (the small
    backbone then lets each token see itself)."""
    model, batch = _model(scene="none", history_frames=0)
    masked = _with(batch, image_valid=torch.zeros(6, 1, dtype=torch.bool))
    out = _outputs(model, masked)
    assert all(torch.isfinite(v).all() for v in out.values())
    blank = _outputs(model, _with(masked, image=torch.zeros_like(batch["image"])))
    for k in out:
        assert torch.allclose(out[k], blank[k], atol=1e-5), k


@pytest.mark.parametrize("scene", ["none", "agents"])
def test_scene_none_ignores_the_agents(scene):
    model, batch = _model(scene=scene)
    moved = _with(batch, agents=batch["agents"] + 5.0,
                  agents_mask=torch.ones_like(batch["agents_mask"]))
    a, b = _outputs(model, batch), _outputs(model, moved)
    assert model.scene_len == (2 if scene == "none" else 2 + A)
    for k in a:
        assert torch.equal(a[k], b[k]) == (scene == "none"), k


def test_stage_two_freezes_the_vision_with_the_backbone():
    model, batch = _model()
    assert model.vision is not None
    vision = {id(p) for p in model.vision.parameters()}
    assert vision <= {id(p) for p in model.backbone_parameters()}
    groups = [model.backbone_parameters(), model.decision_parameters(), model.darf_parameters()]
    assert {id(p) for g in groups for p in g} == {id(p) for p in model.parameters()}
    model.train()
    loss, _ = model.stage1_loss(batch)
    loss.backward()
    assert all(p.grad is not None for p in model.vision.parameters())
    model.zero_grad(set_to_none=True)
    loss, _ = model.stage2_loss(batch)
    loss.backward()
    assert all(p.grad is None for p in model.vision.parameters())


# -- a dataset with images, train and eval ------------------------------------------------------
@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("vision")
    write_synthetic_stores(root, n_logs=5, duration_s=10.0, sample_every=6, seed=1)
    write_synthetic_codebook(root / "cb", k=16)
    make_dataset(root / "samples", root / "cb", root / "plain", logs_dir=root / "logs", seed=0)
    build_residual_stats(root / "samples", root / "cb", root / "res")
    shutil.copytree(root / "plain", root / "ds")
    add_images(root / "ds", size=(SIZE, SIZE), history_frames=1, missing=0.2, seed=0)
    (root / "cfg.toml").write_text(
        "batch_size = 32\ncalibrate_candidates = false\ntune_inference = false\n"
        "[model]\nhidden = 32\nlayers = 1\nheads = 2\ndarf_layers = 1\ntop_m = 4\n"
        "max_prompt_tokens = 32\nmax_answer_tokens = 4\nscene = \"none\"\n")
    return {"root": root, "ds": root / "ds", "plain": root / "plain", "res": root / "res",
            "cfg": root / "cfg.toml"}


def test_items_carry_frames_oldest_first(data):
    ds = AnchorDataset(data["ds"], "train")
    assert ds.has_images and ds.num_frames == 2
    item = ds[0]
    assert item["image"].dtype == torch.uint8 and item["image"].shape == (2, 3, SIZE, SIZE)
    assert item["image_valid"].dtype == torch.bool and item["image_valid"].shape == (2,)
    batch = next(iter(DataLoader(ds, batch_size=len(ds))))
    assert batch["image"].shape == (len(ds), 2, 3, SIZE, SIZE)
    valid = batch["image_valid"]
    assert valid[:, 0].all() and not valid[:, 1].all()  # some current frames are missing
    dark = batch["image"][~valid[:, 1], 1]
    assert int(dark.max()) <= 2  # the missing ones are the blank frame
    assert "image" not in AnchorDataset(data["ds"], "train", images=False)[0]
    assert "image" not in AnchorDataset(data["plain"], "train")[0]


def _invoke(*args: str):
    res = CliRunner().invoke(app, [str(a) for a in args])
    if res.exception is not None and not isinstance(res.exception, SystemExit):
        raise res.exception
    return res


@pytest.fixture(scope="module")
def patch_run(data, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``train --vision patch`` (scene none, from the config file) for 1 + 1 epochs."""
    run = tmp_path_factory.mktemp("patch") / "run"
    res = _invoke("train", data["ds"], "-o", run, "--vision", "patch", "--stage1-epochs", "1",
                  "--stage2-epochs", "1", "--config", data["cfg"], "--residuals", data["res"])
    assert res.exit_code == 0, res.output
    return run


def test_train_patch_records_the_vision(patch_run):
    state = json.loads((patch_run / "checkpoints/last/state.json").read_text())
    mc = state["model_config"]
    assert (mc["vision"], mc["image_size"], mc["history_frames"], mc["scene"]) == (
        "patch", [SIZE, SIZE], 1, "none")
    saved = (patch_run / "config.toml").read_text()
    assert 'vision = "patch"' in saved and 'scene = "none"' in saved


def test_eval_of_a_patch_run(patch_run, data, tmp_path):
    res = _invoke("eval", patch_run, "--dataset", data["ds"], "-o", tmp_path / "ev",
                  "--spread-samples", "0", "--latency-frames", "1")
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "ev/metrics.json").read_text())["model"]["vision"] == "patch"
    # on a dataset without images: refused, naming the dataset, nothing written
    res = _invoke("eval", patch_run, "--dataset", data["plain"], "-o", tmp_path / "ev2")
    assert res.exit_code == 2 and "images" in res.output and not (tmp_path / "ev2").exists()
    assert str(data["plain"]) in res.output


def test_resume_a_patch_run(patch_run, data, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(patch_run, run)
    res = _invoke("train", data["ds"], "-o", run, "--resume", "--stage2-epochs", "2")
    assert res.exit_code == 0, res.output
    state = json.loads((run / "checkpoints/last/state.json").read_text())
    assert state["epochs_done"] == 3 and state["model_config"]["vision"] == "patch"
    res = _invoke("train", data["ds"], "-o", run, "--resume", "--vision", "none")
    assert res.exit_code == 2 and "differs" in res.output


def test_vision_on_a_dataset_without_images_is_refused(data, tmp_path):
    run = tmp_path / "run"
    res = _invoke("train", data["plain"], "-o", run, "--vision", "patch", "--config",
                  data["cfg"])
    assert res.exit_code == 2
    line = res.output.strip()
    assert "\n" not in line and str(data["plain"]) in line and "--images" in line
    assert not run.exists() and list(tmp_path.iterdir()) == []


def _tiny_siglip(folder: Path) -> Path:
    from transformers import SiglipImageProcessor, SiglipVisionConfig, SiglipVisionModel

    torch.manual_seed(0)
    cfg = SiglipVisionConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                             num_attention_heads=2, image_size=32, patch_size=16)
    SiglipVisionModel(cfg).save_pretrained(str(folder))
    SiglipImageProcessor(size={"height": 32, "width": 32}).save_pretrained(str(folder))
    return folder


@pytest.fixture(scope="module")
def hf_run(data, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run with a tiny random SigLIP vision tower, its source folder deleted afterwards."""
    from anchortools.train.config import TrainConfig
    from anchortools.train.loop import train

    root = tmp_path_factory.mktemp("hf")
    src = _tiny_siglip(root / "siglip")
    model = {"hidden": 32, "layers": 1, "heads": 2, "darf_layers": 1, "top_m": 4,
             "max_prompt_tokens": 32, "max_answer_tokens": 4, "vision": "hf",
             "vision_path": str(src)}
    cfg = TrainConfig(stage1_epochs=1, stage2_epochs=1, batch_size=32, model=model,
                      calibrate_candidates=False, tune_inference=False)
    train(data["ds"], None, root / "run", cfg, progress=False)
    shutil.rmtree(src)
    return root / "run"


def test_hf_vision_run_loads_without_its_source(hf_run):
    from safetensors.torch import load_file

    from anchortools.model.run import load_run
    from anchortools.model.vision import HFVision

    assert (hf_run / "vision/preprocessor_config.json").is_file()
    assert not (hf_run / "vision/model.safetensors").exists()  # the checkpoint has the weights
    trained = load_run(hf_run)
    vision = trained.model.vision
    assert isinstance(vision, HFVision)
    assert vision.tokens_per_frame == 4 and vision.image_size == (32, 32)
    saved = load_file(str(trained.checkpoint / "model.safetensors"))
    assert any(k.startswith("vision.tower.") for k in saved)
    for k, v in trained.model.state_dict().items():
        assert torch.equal(v, saved[k]), k


def test_hf_vision_run_evaluates(hf_run, data, tmp_path):
    res = _invoke("eval", hf_run, "--dataset", data["ds"], "-o", tmp_path / "ev",
                  "--spread-samples", "0", "--latency-frames", "1")
    assert res.exit_code == 0, res.output


def test_hf_backbone_reads_images_with_a_leading_masked_frame(tmp_path):
    """The HF backbone's attention mask: a row whose first tokens (its image) are masked stays
    finite and ignores the masked frame."""
    import tokenizers
    import transformers

    from anchortools.model.hf import load_hf

    anchors = synthetic_anchors(K, T)
    batch = synthetic_batch(anchors, 4, H, A, seed=1)
    words = ["<pad>", "<unk>", *(w for w in build_tokenizer(batch["prompt"] + batch["answer"],
                                                           0).vocab if not w.startswith("<"))]
    wl = tokenizers.Tokenizer(tokenizers.models.WordLevel({w: i for i, w in enumerate(words)},
                                                          unk_token="<unk>"))
    wl.pre_tokenizer = tokenizers.pre_tokenizers.Whitespace()
    transformers.PreTrainedTokenizerFast(tokenizer_object=wl, unk_token="<unk>",
                                         pad_token="<pad>").save_pretrained(tmp_path)
    torch.manual_seed(0)
    transformers.Qwen2ForCausalLM(transformers.Qwen2Config(
        vocab_size=len(words), hidden_size=32, intermediate_size=64, num_hidden_layers=1,
        num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=256,
        tie_word_embeddings=True)).save_pretrained(tmp_path)
    lm, tok = load_hf(tmp_path, K)
    cfg = ModelConfig(num_anchors=K, steps=T, history_steps=H, max_agents=A, agent_features=8,
                      hidden=32, heads=4, top_m=3, backbone="hf", hf_path=str(tmp_path),
                      vision="patch", image_size=[SIZE, SIZE], scene="none",
                      max_answer_tokens=3)
    model = AnchorVLA(cfg, anchors, tok, lm=lm).eval()
    with torch.no_grad():  # DARF's velocity head starts at zero (see _model)
        for p in model.darf.vel_head[2].parameters():
            p.normal_(0, 0.1)
    batch["image"] = torch.randint(0, 256, (4, 1, 3, SIZE, SIZE), dtype=torch.uint8)
    batch["image_valid"] = torch.tensor([[False], [True], [False], [True]])
    batch = Processor(tok, cfg)(batch)
    a = _outputs(model, batch)
    b = _outputs(model, _with(batch, image=255 - batch["image"]))
    assert all(torch.isfinite(v).all() for v in a.values())
    for k in a:
        assert torch.allclose(a[k][0::2], b[k][0::2], atol=1e-5), k  # the masked rows
        assert not torch.allclose(a[k][1::2], b[k][1::2]), k  # the valid ones
    assert torch.isfinite(model.predict(batch).trajectory).all()

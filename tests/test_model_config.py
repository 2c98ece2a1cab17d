"""ModelConfig validation and round trip; the small backbone's tokenizer."""

from __future__ import annotations

import json

import pytest

from anchortools.dataset.prompts import TARGET_POINT_TOKEN, anchor_suffix, special_tokens
from anchortools.model.config import ModelConfig
from anchortools.model.tokenizer import build_tokenizer, load_tokenizer

BASE = {"num_anchors": 100, "steps": 10, "history_steps": 4, "max_agents": 16,
        "agent_features": 8}


def test_defaults_and_round_trip():
    cfg = ModelConfig(**BASE)
    assert (cfg.top_m, cfg.hidden, cfg.decision, cfg.flow, cfg.flow_steps, cfg.backbone) == (
        6, 128, "ar", "residual", 2, "small")
    d = json.loads(json.dumps(cfg.to_dict()))
    assert ModelConfig.from_dict(d) == cfg
    other = ModelConfig(**BASE, decision="none", flow="full", full_scale=10.4)
    assert ModelConfig.from_dict(other.to_dict()) == other
    assert other.num_candidates == 100 and cfg.num_candidates == 6


@pytest.mark.parametrize(("field", "value"), [
    ("num_anchors", 0), ("steps", -1), ("top_m", 101), ("hidden", 30), ("decision", "mlp"),
    ("flow", "diffusion"), ("backbone", "gpt"), ("flow_steps", 0), ("residual_scale", 0.0),
    ("full_scale", -1.0), ("lm_loss_weight", -0.1), ("max_agents", -1),
    ("max_prompt_tokens", 2), ("layers", 1.5),
])
def test_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        ModelConfig(**{**BASE, field: value})


def test_hf_needs_a_path_and_unknown_keys_fail():
    with pytest.raises(ValueError, match="hf_path"):
        ModelConfig(**BASE, backbone="hf")
    with pytest.raises(ValueError, match="bogus"):
        ModelConfig.from_dict({**BASE, "bogus": 1})
    with pytest.raises(ValueError, match="steps"):
        ModelConfig.from_dict({k: v for k, v in BASE.items() if k != "steps"})


def test_tokenizer_is_deterministic_and_round_trips(tmp_path):
    texts = [f"Current speed: 5.3 m/s. Target waypoint: {TARGET_POINT_TOKEN}{TARGET_POINT_TOKEN}.",
             f"Waypoints: {anchor_suffix(7)}", "Q: What is the navigation command?"]
    tok = build_tokenizer(texts, 12)
    assert build_tokenizer(texts[::-1], 12).vocab == tok.vocab
    for s in special_tokens(12):
        assert tok.encode(s) == [tok.token_id(s)]
    ids = tok.encode(texts[0])
    assert ids.count(tok.token_id(TARGET_POINT_TOKEN)) == 2 and tok.unk_id not in ids
    assert tok.encode("Waypoints: <ANCHOR> <anchor_3>")[-2:] == [tok.control_id, tok.anchor_ids[3]]
    assert tok.encode("speed 987") == [tok.token_id("speed"), *(tok.token_id(c) for c in "987")]
    assert tok.encode("zebra") == [tok.unk_id]
    assert tok.anchor_ids == [tok.token_id(f"<anchor_{k}>") for k in range(12)]
    loaded = load_tokenizer(tok.save(tmp_path / "tok"))
    assert loaded.vocab == tok.vocab and loaded.num_anchors == 12
    assert load_tokenizer(tok.save(tmp_path / "t.json")).encode(texts[1]) == tok.encode(texts[1])


def test_a_config_saved_before_the_darf_switches_loads_as_it_was_trained() -> None:
    """Configs written before ``darf_anchor_state`` / ``darf_ego_film`` existed were trained
    without them: loading one keeps them off, while a new config has them on."""
    from anchortools.model.config import ModelConfig

    new = ModelConfig(num_anchors=8, steps=4, history_steps=2, max_agents=2, agent_features=8)
    assert new.darf_anchor_state and new.darf_ego_film
    old = new.to_dict()
    del old["darf_anchor_state"], old["darf_ego_film"]
    back = ModelConfig.from_dict(old)
    assert not back.darf_anchor_state and not back.darf_ego_film
    assert ModelConfig.from_dict(new.to_dict()) == new

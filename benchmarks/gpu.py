"""The paper's extra-latency figures at batch 1: the AR decision and DARF (M = 6, 2 Euler steps)
of AnchorVLA on a Qwen2-0.5B-sized backbone with random weights (nothing is downloaded).

    python benchmarks/gpu.py --device cuda            # the figures for docs/benchmarks.md
    python benchmarks/gpu.py --device cpu --size tiny # a smoke run anywhere

Per frame (one row, batch 1, after warm-up), with the device synchronised around each part
(the model's own timings): ``decision`` = the backbone pass over the prompt and the control
token plus the anchor logits (the AR decision, no reasoning text), ``darf`` = the M candidates'
confidence and flow (``flow_steps`` Euler steps), ``total`` = the whole ``predict`` call.
Median and p95 over frames, beside the paper's (18 ms DARF, 64 ms AR decision) and our
targets (<= 5 ms DARF, <= 30 ms AR decision on an H100).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

#: Qwen2-0.5B's shape (config.json of Qwen/Qwen2-0.5B), and a tiny one for smoke runs.
SIZES = {
    "qwen0.5b": dict(hidden_size=896, intermediate_size=4864, num_hidden_layers=24,
                     num_attention_heads=14, num_key_value_heads=2, vocab_size=151936),
    "tiny": dict(hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                 num_attention_heads=4, num_key_value_heads=2, vocab_size=2000),
}
PAPER_MS = {"darf": 18.0, "decision": 64.0}
TARGET_MS = {"darf": 5.0, "decision": 30.0}


def _save_random_qwen(path: Path, size: str, words: list[str]) -> None:
    import tokenizers
    import transformers

    shape = SIZES[size]
    base = ["<pad>", "<unk>", *dict.fromkeys(w for w in words if not w.startswith("<"))]
    vocab = {w: i for i, w in enumerate(base)}
    for i in range(len(vocab), shape["vocab_size"] - 256):  # a vocabulary of the real size
        vocab[f"w{i}"] = i
    wl = tokenizers.Tokenizer(tokenizers.models.WordLevel(vocab, unk_token="<unk>"))
    wl.pre_tokenizer = tokenizers.pre_tokenizers.Whitespace()
    tok = transformers.PreTrainedTokenizerFast(tokenizer_object=wl, unk_token="<unk>",
                                               pad_token="<pad>")
    tok.save_pretrained(path)
    cfg = transformers.Qwen2Config(**shape, max_position_embeddings=1024,
                                   tie_word_embeddings=True)
    torch.manual_seed(0)
    transformers.Qwen2ForCausalLM(cfg).save_pretrained(path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--size", choices=sorted(SIZES), default="qwen0.5b")
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--top-m", type=int, default=6)
    ap.add_argument("--flow-steps", type=int, default=2)
    ap.add_argument("--dtype", choices=["float32", "bfloat16", "float16"], default=None)
    ap.add_argument("--json", action="store_true", help="print one JSON document")
    args = ap.parse_args()

    from anchortools.model.config import ModelConfig
    from anchortools.model.hf import load_hf
    from anchortools.model.planner import AnchorVLA
    from anchortools.model.processor import Processor
    from anchortools.testing.batches import synthetic_anchors, synthetic_batch

    dev = torch.device(args.device)
    dtype = getattr(torch, args.dtype) if args.dtype else (
        torch.bfloat16 if dev.type == "cuda" else torch.float32)
    k, steps, hist, agents = 100, 10, 4, 16
    anchors = synthetic_anchors(k, steps)
    batch = synthetic_batch(anchors, 1, hist, agents, seed=0)
    with tempfile.TemporaryDirectory() as tmp:
        _save_random_qwen(Path(tmp), args.size, " ".join(batch["prompt"]).split())
        lm, tok = load_hf(tmp, k)
        cfg = ModelConfig(num_anchors=k, steps=steps, history_steps=hist, max_agents=agents,
                          agent_features=8, top_m=args.top_m, flow_steps=args.flow_steps,
                          backbone="hf", hf_path=tmp, reason_first=False,
                          max_answer_tokens=0)
        model = AnchorVLA(cfg, anchors, tok, lm=lm).to(dev)
        batch = Processor(tok, cfg)(batch)
    model.backbone.to(dtype)
    model.eval()
    parts: dict[str, list[float]] = {"decision": [], "darf": [], "total": []}
    gen = torch.Generator(device=dev).manual_seed(0)
    with torch.inference_mode():
        for i in range(args.warmup + args.frames):
            t0 = time.perf_counter()
            pred = model.predict(batch, generator=gen)
            if dev.type == "cuda":
                torch.cuda.synchronize(dev)
            wall = time.perf_counter() - t0
            if i >= args.warmup:
                tm = pred.timings
                parts["decision"].append(tm["backbone"] + tm["decision"])
                parts["darf"].append(tm["darf"])
                parts["total"].append(wall)
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu"
    out = {"device": name, "size": args.size, "dtype": str(dtype).removeprefix("torch."),
           "top_m": args.top_m, "flow_steps": args.flow_steps, "frames": args.frames,
           "parameters_m": sum(p.numel() for p in model.parameters()) / 1e6, "ms": {}}
    for part, vals in parts.items():
        v = np.asarray(vals) * 1e3
        out["ms"][part] = {"median": float(np.median(v)), "p95": float(np.percentile(v, 95))}
    if args.json:
        print(json.dumps(out, indent=2))
        return
    print(f"{name}, {args.size} ({out['parameters_m']:.0f} M parameters, {out['dtype']}), "
          f"batch 1, M={args.top_m}, {args.flow_steps} Euler steps, {args.frames} frames")
    for part in ("decision", "darf", "total"):
        m = out["ms"][part]
        ref = (f"   paper {PAPER_MS[part]:.0f} ms, target <= {TARGET_MS[part]:.0f} ms"
               if part in PAPER_MS else "")
        print(f"  {part:<9} median {m['median']:8.2f} ms   p95 {m['p95']:8.2f} ms{ref}")


if __name__ == "__main__":
    main()

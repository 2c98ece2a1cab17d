"""Does ``torch.compile`` pay for training on CPU? Eager against compiled, in one process.

    python benchmarks/train_compile.py [--threads 1] [--repeats 5] [--batch-size 32]

The two parts that carry the default config's training steps, at its sizes (hidden 128,
2 layers, 4 heads; DARF 2 layers, T = 10, M = 6 candidates; rows of 50-65 real tokens, the
lengths varying per batch as the length buckets give them):

- stage 1: the small backbone's layers (:meth:`SmallBackbone.forward`, packed real tokens),
  forward and backward;
- stage 2: DARF's velocity (one matched anchor per row) and confidence (M candidates) over a
  cached context, forward and backward.

Each is run eager and ``torch.compile(..., dynamic=True)`` (sizes vary per batch, so one graph
for every length) over the same 8 batches, alternating, ``--repeats`` times after the compiled
one's warm-up; the table gives the median seconds of a pass over the 8 batches, the ratio, and
the compile-and-warm-up time that a training run pays once. Break-even: the steps a run must
take before the compiled part has paid its compile time back.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch

from anchortools.model.backbone import SmallBackbone
from anchortools.model.darf import DARF

Batches = list[tuple[torch.Tensor, ...]]


def _backbone_batches(batch: int, hidden: int) -> Batches:
    gen = torch.Generator().manual_seed(0)
    out = []
    for length in (52, 57, 61, 64, 58, 55, 60, 63):
        embeds = torch.randn(batch, length, hidden, generator=gen, requires_grad=True)
        mask = torch.rand(batch, length, generator=gen) > 0.1
        mask[:, 0] = True
        out.append((embeds, mask))
    return out


def _darf_batches(batch: int, hidden: int, steps: int, m: int) -> Batches:
    gen = torch.Generator().manual_seed(1)
    out = []
    for width in (41, 45, 48, 50, 44, 47, 43, 49):
        ctx = torch.randn(batch, width, hidden, generator=gen)
        mask = torch.ones(batch, width, dtype=torch.bool)
        z = torch.randn(batch, 1, steps, 2, generator=gen)
        t = torch.rand(batch, 1, generator=gen)
        anchor = torch.randn(batch, 1, steps, 2, generator=gen) * 10
        cand = torch.randn(batch, m, steps, 2, generator=gen) * 10
        out.append((ctx, mask, z, t, anchor, cand))
    return out


def _timed(fn: Callable[[], None]) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def _compare(name: str, run_eager: Callable[[], None], run_compiled: Callable[[], None],
             repeats: int, steps_per_pass: int) -> str:
    compile_s = _timed(run_compiled) + _timed(run_compiled)  # compile, then one warm pass
    eager, compiled = [], []
    for _ in range(repeats):
        eager.append(_timed(run_eager))
        compiled.append(_timed(run_compiled))
    e, c = statistics.median(eager), statistics.median(compiled)
    saved = (e - c) / steps_per_pass
    even = f"{compile_s / saved:,.0f}" if saved > 0 else "never"
    return (f"| {name} | {e:.3f} | {c:.3f} | {e / c:.2f}× | {compile_s:.1f} | {even} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--batch-size", type=int, default=32)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    hidden, steps, m = 128, 10, 6

    torch.manual_seed(0)
    eager_bb = SmallBackbone(600, hidden, 2, 4, 512)
    comp_bb = SmallBackbone(600, hidden, 2, 4, 512)
    comp_bb.load_state_dict(eager_bb.state_dict())
    comp_bb._run = torch.compile(comp_bb._run, dynamic=True)  # type: ignore[method-assign]
    bb_data = _backbone_batches(args.batch_size, hidden)

    def backbone(model: SmallBackbone) -> Callable[[], None]:
        def run() -> None:
            for embeds, mask in bb_data:
                model(embeds, mask).square().mean().backward()
        return run

    eager_darf = DARF(hidden, steps, hidden, 4, 2)
    comp_darf = DARF(hidden, steps, hidden, 4, 2)
    comp_darf.load_state_dict(eager_darf.state_dict())
    vel = torch.compile(comp_darf.velocity, dynamic=True)
    conf = torch.compile(comp_darf.confidence, dynamic=True)
    darf_data = _darf_batches(args.batch_size, hidden, steps, m)

    def darf(model: DARF, velocity: Callable, confidence: Callable) -> Callable[[], None]:
        def run() -> None:
            for ctx, mask, z, t, anchor, cand in darf_data:
                c, cm = model.context(ctx, mask)
                loss = velocity(z, t, anchor, c, cm).abs().mean()
                loss = loss + confidence(cand, c, cm).logsumexp(-1).mean()
                loss.backward()
        return run

    print(f"{args.threads} thread(s), batch {args.batch_size}, 8 batches a pass, median of "
          f"{args.repeats} alternating passes")
    print("| part (forward + backward) | eager s/pass | compiled s/pass | speed-up | "
          "compile + warm-up (s) | break-even (steps) |")
    print("|---|---:|---:|---:|---:|---:|")
    print(_compare("stage 1: small backbone", backbone(eager_bb), backbone(comp_bb),
                   args.repeats, len(bb_data)))
    print(_compare("stage 2: DARF velocity + confidence",
                   darf(eager_darf, eager_darf.velocity, eager_darf.confidence),
                   darf(comp_darf, vel, conf), args.repeats, len(darf_data)))


if __name__ == "__main__":
    main()

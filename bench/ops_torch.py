"""PyTorch's side of `mmsim bench ops`: the same operations at the same shapes, on the same card.

It prints one JSON object per measurement, with the keys of `mmsim bench ops --json`.

usage: python3 bench/ops_torch.py [--repeats 10]
"""
import argparse
import json
import time

import torch
import torch.nn.functional as F


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--repeats", type=int, default=10)
    args = p.parse_args()
    dev = "cuda"

    def time_it(op, shape, variant, flops, f, per=1):
        """The median ms of `f`, divided by `per` (the links of a chain)."""
        f()
        torch.cuda.synchronize()
        ms = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            f()
            torch.cuda.synchronize()
            ms.append((time.perf_counter() - t) * 1e3)
        m = sorted(ms)[len(ms) // 2] / per
        print(json.dumps({"op": op, "shape": shape, "variant": variant, "ms": m, "tflops": flops / (m / 1e3) / 1e12}))

    n = 4096
    for dt, name in [(torch.float32, "F32"), (torch.bfloat16, "Bf16")]:
        a = torch.randn(n, n, device=dev, dtype=dt)
        b = torch.randn(n, n, device=dev, dtype=dt)
        time_it("matmul", f"{n}x{n}x{n}", f"torch {name}", 2 * n**3, lambda: a @ b)

    bn, ch, px = 192, 128, 32
    flops = 2 * bn * px * px * ch * ch * 9
    for dt, name in [(torch.float32, "F32"), (torch.bfloat16, "Bf16")]:
        x = torch.randn(bn, ch, px, px, device=dev, dtype=dt)
        w = torch.randn(ch, ch, 3, 3, device=dev, dtype=dt)
        time_it("conv3x3", f"[{bn},{ch},{px},{px}]->{ch}", f"torch {name}", flops, lambda: F.conv2d(x, w, padding=1))
    # Group norm at that shape and at batch 1's (mmsim's `--only small` rows).
    for n, c, side in [(bn, ch, px), (12, 128, 64), (12, 512, 8)]:
        x = torch.randn(n, c, side, side, device=dev)
        time_it("group norm", f"[{n},{c},{side},{side}]", "torch f32 (TB/s)", 2 * x.numel() * 4, lambda: F.group_norm(x, 32))

    heads, length, dh = 4, 1024, 64
    flops = 4 * bn * heads * length * length * dh
    for dt, name in [(torch.float32, "F32"), (torch.bfloat16, "Bf16")]:
        q = torch.randn(bn, heads, length, dh, device=dev, dtype=dt)
        time_it("attention", f"[{bn},{heads},{length},{dh}]", f"torch sdpa {name}", flops,
                lambda: F.scaled_dot_product_attention(q, q, q))

    # What a small kernel costs: a chain of mean-subtractions, timed per link (`--only small`).
    links, x = 100, torch.randn(12, 4096, device=dev)

    def chain():
        y = x
        for _ in range(links):
            y = y - y.mean(1, keepdim=True)
        return y
    time_it("mean-subtract chain", f"[12,4096] x{links}", "torch f32, per link", 0, chain, per=links)

    # Forward and backward at the `paper` model's batch-2 training shapes (mmsim's
    # `BackwardBench`): f32 tensors, the convolutions and attention under bf16 autocast.
    def forward_backward(op, shape, variant, work, x, f):
        def step():
            x.grad = None
            with torch.autocast("cuda", dtype=torch.bfloat16):
                y = f(x)
            y.float().sum().backward()
        time_it(op, shape, f"forward+backward {variant}", work, step)

    bn = 24
    for ch, px in [(128, 64), (256, 32)]:
        x = torch.randn(bn, ch, px, px, device=dev, requires_grad=True)
        w = torch.randn(ch, ch, 3, 3, device=dev, requires_grad=True)
        gn = torch.nn.GroupNorm(32, ch).to(dev)
        shape = f"[{bn},{ch},{px},{px}]"
        flops = 3 * 2 * bn * px * px * ch * ch * 9
        nbytes = 2 * x.numel() * 4
        forward_backward("conv3x3", shape, "torch Bf16", flops, x, lambda x: F.conv2d(x, w, padding=1))
        forward_backward("group norm", shape, "torch f32 (TB/s)", nbytes, x, gn)
        forward_backward("silu", shape, "torch f32 (TB/s)", nbytes, x, F.silu)
        forward_backward("norm, silu, conv", shape, "torch Bf16", flops, x,
                         lambda x: F.conv2d(F.silu(gn(x)), w, padding=1))
    q = torch.randn(bn, length, heads * dh, device=dev, requires_grad=True)
    split = lambda t: t.view(bn, length, heads, dh).transpose(1, 2)
    forward_backward("attention", f"[{bn},{heads},{length},{dh}]", "torch sdpa Bf16",
                     3 * 4 * bn * heads * length * length * dh, q,
                     lambda q: F.scaled_dot_product_attention(split(q), split(q), split(q)))


if __name__ == "__main__":
    torch.backends.cuda.matmul.allow_tf32 = False
    main()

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

    def time_it(op, shape, variant, flops, f):
        f()
        torch.cuda.synchronize()
        ms = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            f()
            torch.cuda.synchronize()
            ms.append((time.perf_counter() - t) * 1e3)
        m = sorted(ms)[len(ms) // 2]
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
    x = torch.randn(bn, ch, px, px, device=dev)
    time_it("group norm", f"[{bn},{ch},{px},{px}]", "torch f32 (TB/s)", 2 * x.numel() * 4, lambda: F.group_norm(x, 32))

    heads, length, dh = 4, 1024, 64
    flops = 4 * bn * heads * length * length * dh
    for dt, name in [(torch.float32, "F32"), (torch.bfloat16, "Bf16")]:
        q = torch.randn(bn, heads, length, dh, device=dev, dtype=dt)
        time_it("attention", f"[{bn},{heads},{length},{dh}]", f"torch sdpa {name}", flops,
                lambda: F.scaled_dot_product_attention(q, q, q))


if __name__ == "__main__":
    torch.backends.cuda.matmul.allow_tf32 = False
    main()

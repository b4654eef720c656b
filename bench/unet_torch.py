"""The PyTorch reference of mmsim's video UNet, for timing on the same card.

The same architecture as `model/src/video/` (widths, residual blocks, temporal convolutions,
spatial transformers with self- and cross-attention, temporal transformers, attention
placement), built from the same preset JSON, in bf16 autocast with `scaled_dot_product_attention`.
It prints one JSON object per measurement, with the keys of `mmsim bench model --json`.

usage: python3 bench/unet_torch.py model/presets/paper.json [--batch 1,16] [--train-batch 18,8]
                                   [--clip-steps 10,20,50] [--compile] [--cuda-graph]
"""
import argparse
import json
import math
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


def gn(groups, c):
    return nn.GroupNorm(min(groups, c), c)


class ResBlock(nn.Module):
    def __init__(self, cin, cout, ctime, groups, dropout):
        super().__init__()
        self.norm1, self.conv1 = gn(groups, cin), nn.Conv2d(cin, cout, 3, padding=1)
        self.time = nn.Linear(ctime, cout)
        self.norm2, self.dropout = gn(groups, cout), nn.Dropout(dropout)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1)
        nn.init.zeros_(self.conv2.weight)
        nn.init.zeros_(self.conv2.bias)
        self.skip = nn.Conv2d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x, temb):
        h = self.conv1(F.silu(self.norm1(x)))
        h = h + self.time(F.silu(temb))[:, :, None, None]
        h = self.conv2(self.dropout(F.silu(self.norm2(h))))
        return self.skip(x) + h


class TemporalConv(nn.Module):
    def __init__(self, c, depth, groups, frames):
        super().__init__()
        self.frames = frames
        self.norms = nn.ModuleList(gn(groups, c) for _ in range(depth))
        self.convs = nn.ModuleList(nn.Conv3d(c, c, (3, 1, 1), padding=(1, 0, 0)) for _ in range(depth))
        nn.init.zeros_(self.convs[-1].weight)
        nn.init.zeros_(self.convs[-1].bias)

    def forward(self, x):  # [B*F, C, H, W]
        n, c, h, w = x.shape
        y = x
        for norm, conv in zip(self.norms, self.convs):
            y = F.silu(norm(y))
            y = y.view(n // self.frames, self.frames, c, h, w).transpose(1, 2)
            y = conv(y).transpose(1, 2).reshape(n, c, h, w)
        return x + y


class Attention(nn.Module):
    def __init__(self, c, cctx, heads):
        super().__init__()
        self.heads = heads
        self.q, self.k, self.v = nn.Linear(c, c, bias=False), nn.Linear(cctx, c, bias=False), nn.Linear(cctx, c, bias=False)
        self.out = nn.Linear(c, c)

    def forward(self, x, ctx):
        n, lq, c = x.shape
        split = lambda t: t.view(n, t.shape[1], self.heads, c // self.heads).transpose(1, 2)
        o = F.scaled_dot_product_attention(split(self.q(x)), split(self.k(ctx)), split(self.v(ctx)))
        return self.out(o.transpose(1, 2).reshape(n, lq, c))


class FeedForward(nn.Module):
    def __init__(self, c, mult):
        super().__init__()
        self.proj_in, self.proj_out = nn.Linear(c, 2 * mult * c), nn.Linear(mult * c, c)

    def forward(self, x):
        a, g = self.proj_in(x).chunk(2, dim=-1)
        return self.proj_out(a * F.gelu(g))


class SpatialTransformer(nn.Module):
    def __init__(self, c, ccond, heads, ff, groups):
        super().__init__()
        self.norm, self.proj_in = gn(groups, c), nn.Linear(c, c)
        self.n1, self.self_attn = nn.LayerNorm(c), Attention(c, c, heads)
        self.n2, self.cross_attn = nn.LayerNorm(c), Attention(c, ccond, heads)
        self.n3, self.ff = nn.LayerNorm(c), FeedForward(c, ff)
        self.proj_out = nn.Linear(c, c)
        nn.init.zeros_(self.proj_out.weight)
        nn.init.zeros_(self.proj_out.bias)

    def forward(self, x, cond):
        n, c, h, w = x.shape
        t = self.proj_in(self.norm(x).flatten(2).transpose(1, 2))
        u = self.n1(t)
        t = t + self.self_attn(u, u)
        t = t + self.cross_attn(self.n2(t), cond)
        t = t + self.ff(self.n3(t))
        return x + self.proj_out(t).transpose(1, 2).reshape(n, c, h, w)


class TemporalAttention(nn.Module):
    def __init__(self, c, frames, heads, ff):
        super().__init__()
        self.frames = frames
        self.norm, self.proj_in = nn.LayerNorm(c), nn.Linear(c, c)
        self.position = nn.Parameter(torch.randn(frames, c) * 0.02)
        self.attn, self.proj_out = Attention(c, c, heads), nn.Linear(c, c)
        self.n2, self.ff = nn.LayerNorm(c), FeedForward(c, ff)
        for m in (self.proj_out, self.ff.proj_out):
            nn.init.zeros_(m.weight)
            nn.init.zeros_(m.bias)

    def forward(self, x):
        n, c, h, w = x.shape
        b, f = n // self.frames, self.frames
        t = x.view(b, f, c, h * w).permute(0, 3, 1, 2).reshape(b * h * w, f, c)
        u = self.proj_in(self.norm(t)) + self.position
        t = t + self.proj_out(self.attn(u, u))
        t = t + self.ff(self.n2(t))
        return t.view(b, h * w, f, c).permute(0, 2, 3, 1).reshape(n, c, h, w)


class Layer(nn.Module):
    def __init__(self, cfg, cin, cout, attention):
        super().__init__()
        heads = max(cout // cfg["head_dim"], 1)
        self.resnet = ResBlock(cin, cout, 4 * cfg["base_channels"], cfg["norm_groups"], cfg["dropout"])
        self.tconv = TemporalConv(cout, cfg["temporal_convs"], cfg["norm_groups"], cfg["frames"])
        self.spatial = SpatialTransformer(cout, cfg["cond_dim"], heads, cfg["ff_mult"], cfg["norm_groups"]) if attention else None
        self.tattn = TemporalAttention(cout, cfg["frames"], heads, cfg["ff_mult"]) if attention else None

    def forward(self, x, temb, cond):
        x = self.tconv(self.resnet(x, temb))
        if self.spatial is not None:
            x = self.tattn(self.spatial(x, cond))
        return x


class UNet3d(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        b, t, d = cfg["base_channels"], 4 * cfg["base_channels"], cfg["cond_dim"]
        self.time_embed = nn.Sequential(nn.Linear(b, t), nn.SiLU(), nn.Linear(t, t))
        self.cond_embed = nn.Sequential(nn.Linear(d, 4 * d), nn.SiLU(), nn.Linear(4 * d, d))
        self.cond_position = nn.Parameter(torch.randn(cfg["cond_tokens"], d) * 0.02)
        self.conv_in = nn.Conv2d(3 + 3 * cfg["context_frames"], b, 3, padding=1)
        chans = [m * b for m in cfg["channel_mults"]]
        attn = lambda level: (cfg["image_size"] >> level) in cfg["attention_resolutions"]
        skips, ch = [b], b
        self.down = nn.ModuleList()
        for l, c in enumerate(chans):
            layers = nn.ModuleList()
            for _ in range(cfg["layers_per_block"]):
                layers.append(Layer(cfg, ch, c, attn(l)))
                ch = c
                skips.append(ch)
            sample = nn.Conv2d(ch, ch, 3, stride=2, padding=1) if l != len(chans) - 1 else None
            if sample is not None:
                skips.append(ch)
            self.down.append(nn.ModuleDict({"layers": layers, **({"sample": sample} if sample is not None else {})}))
        self.mid = nn.ModuleList([Layer(cfg, ch, ch, True), Layer(cfg, ch, ch, False)])
        self.up = nn.ModuleList()
        for l in reversed(range(len(chans))):
            layers = nn.ModuleList()
            for _ in range(cfg["layers_per_block"] + 1):
                layers.append(Layer(cfg, ch + skips.pop(), chans[l], attn(l)))
                ch = chans[l]
            sample = nn.Conv2d(ch, ch, 3, padding=1) if l != 0 else None
            self.up.append(nn.ModuleDict({"layers": layers, **({"sample": sample} if sample is not None else {})}))
        self.norm_out, self.conv_out = gn(cfg["norm_groups"], b), nn.Conv2d(b, 3, 3, padding=1)

    def forward(self, noisy, context, t, cond):
        b, f, _, h, w = noisy.shape
        x = torch.cat([noisy, context.reshape(b, 1, -1, h, w).expand(b, f, -1, h, w)], 2).reshape(b * f, -1, h, w)
        half = self.cfg["base_channels"] // 2
        freqs = torch.exp(-math.log(10000) * torch.arange(half, device=t.device) / half)
        args = t[:, None].float() * freqs[None]
        temb = self.time_embed(torch.cat([args.cos(), args.sin()], 1))
        temb = temb[:, None].expand(b, f, -1).reshape(b * f, -1)
        cond = cond + self.cond_embed(cond) + self.cond_position
        cond = cond.reshape(b * f, cond.shape[2], cond.shape[3])
        x = self.conv_in(x)
        skips = [x]
        for level in self.down:
            for layer in level["layers"]:
                x = layer(x, temb, cond)
                skips.append(x)
            if "sample" in level:
                x = level["sample"](x)
                skips.append(x)
        for layer in self.mid:
            x = layer(x, temb, cond)
        for level in self.up:
            for layer in level["layers"]:
                x = layer(torch.cat([x, skips.pop()], 1), temb, cond)
            if "sample" in level:
                x = level["sample"](F.interpolate(x, scale_factor=2, mode="nearest"))
        return self.conv_out(F.silu(self.norm_out(x))).reshape(b, f, 3, h, w)


def bench(fn, repeats):
    """Median milliseconds of a call on the GPU; of the host's part, the time until the call
    returns, before the sync; and of the calling thread's CPU time over that part (the
    counterparts of `host_ms` and `host_cpu_ms` in `mmsim bench model`)."""
    fn()
    torch.cuda.synchronize()
    times, host, host_cpu = [], [], []
    for _ in range(repeats):
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        t0, c0 = time.perf_counter(), time.thread_time()
        start.record()
        fn()
        end.record()
        host.append((time.perf_counter() - t0) * 1e3)
        host_cpu.append((time.thread_time() - c0) * 1e3)
        torch.cuda.synchronize()
        times.append(start.elapsed_time(end))
    mid = lambda v: sorted(v)[len(v) // 2]  # as mmsim's median
    return mid(times), mid(host), mid(host_cpu)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("preset")
    p.add_argument("--batch", default="1,16")
    p.add_argument("--train-batch", default="18,8", help="training batches, tried in turn; one that runs out of memory is reported as such")
    p.add_argument("--clip-steps", default="10,20,50")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--compile", action="store_true", help="also time torch.compile (CUDA graphs)")
    p.add_argument("--only-compiled", action="store_true", help="with --compile, skip the eager runs")
    p.add_argument("--mode", default="reduce-overhead", help="torch.compile mode (reduce-overhead uses CUDA graphs)")
    p.add_argument("--cuda-graph", action="store_true", help="also time each eager clip captured as one CUDA graph (torch.cuda.graph), as mmsim's `--cuda-graph`")
    p.add_argument("--flops", type=float, default=None, help="FLOPs of one batch-1 step (from mmsim model-info)")
    p.add_argument("--profile", action="store_true", help="print the CUDA kernels of one batch-1 step by total time (stderr), then exit")
    a = p.parse_args()
    preset = json.load(open(a.preset))
    cfg = preset["unet"]
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    dev = "cuda"
    net = UNet3d(cfg).to(dev)
    params = sum(p.numel() for p in net.parameters())
    print(json.dumps({"what": "params", "params": params}), flush=True)
    hctx, f, s, k, d = cfg["context_frames"], cfg["frames"], cfg["image_size"], cfg["cond_tokens"], cfg["cond_dim"]
    label = "torch eager bf16"

    def inputs(b):
        g = torch.Generator(device=dev).manual_seed(0)
        return (torch.randn(b, f, 3, s, s, device=dev, generator=g), torch.randn(b, hctx, 3, s, s, device=dev, generator=g),
                torch.full((b,), 500.0, device=dev), torch.randn(b, f, k, d, device=dev, generator=g))

    def emit(what, batch, timing, flops_mult):
        ms, host_ms, host_cpu_ms = timing
        tf = a.flops * flops_mult / (ms / 1e3) / 1e12 if a.flops else None
        print(json.dumps({"preset": preset["preset"], "device": torch.cuda.get_device_name(), "what": what, "impl": label, "batch": batch, "ms": ms, "host_ms": host_ms, "host_cpu_ms": host_cpu_ms, "tflops": tf}), flush=True)

    if a.profile:
        # The counterpart of CubeCL's per-kernel summary (`PROFILE=1 scripts/gpu-bench.sh profile-b1`).
        net.eval()
        x = inputs(1)
        with torch.no_grad(), torch.autocast("cuda", dtype=torch.bfloat16):
            bench(lambda: net(*x), 3)
            with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CUDA]) as prof:
                net(*x)
                torch.cuda.synchronize()
        try:
            table = prof.key_averages().table(sort_by="device_time_total", row_limit=30)
        except (AttributeError, KeyError):  # torch before the rename
            table = prof.key_averages().table(sort_by="cuda_time_total", row_limit=30)
        print(table, file=sys.stderr)
        return
    models = [] if a.compile and a.only_compiled else [("torch eager bf16", net)]
    if a.compile:
        models.append((f"torch.compile {a.mode} bf16", torch.compile(net, mode=a.mode)))
    for label, m in models:
        net.eval()
        with torch.no_grad(), torch.autocast("cuda", dtype=torch.bfloat16):
            for b in [int(x) for x in a.batch.split(",")]:
                x = inputs(b)
                emit("denoise", b, bench(lambda: m(*x), a.repeats), b)
            x = inputs(1)
            for steps in [int(v) for v in a.clip_steps.split(",") if int(v or 0) > 0]:
                def clip():
                    y = x[0]
                    for i in range(steps):
                        y = y - 0.01 * m(y, x[1], x[2], x[3])
                emit(f"clip@{steps}", 1, bench(clip, max(a.repeats // 2, 3)), steps)
                if a.cuda_graph and m is net:
                    # Warmed up on a side stream, then captured; autocast may not cache its casts
                    # across a capture (torch.cuda.graph's documentation).
                    with torch.autocast("cuda", dtype=torch.bfloat16, cache_enabled=False):
                        side = torch.cuda.Stream()
                        side.wait_stream(torch.cuda.current_stream())
                        with torch.cuda.stream(side):
                            clip()
                        torch.cuda.current_stream().wait_stream(side)
                        graph = torch.cuda.CUDAGraph()
                        with torch.cuda.graph(graph):
                            clip()
                    eager_label, label = label, label + ", CUDA graph"
                    emit(f"clip@{steps}", 1, bench(graph.replay, max(a.repeats // 2, 3)), steps)
                    label = eager_label
        for tb in [int(v) for v in a.train_batch.split(",") if int(v) > 0]:
            net.train()
            opt = torch.optim.Adam(net.parameters(), lr=1e-4, betas=(0.9, 0.99), fused=True)
            x = inputs(tb)
            target = torch.randn_like(x[0])

            def step():
                opt.zero_grad(set_to_none=True)
                with torch.autocast("cuda", dtype=torch.bfloat16):
                    loss = F.mse_loss(m(*x).float(), target)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
                opt.step()
            try:
                emit("train step", tb, bench(step, max(a.repeats // 2, 3)), 3 * tb)
            except torch.OutOfMemoryError:
                print(json.dumps({"what": "train step", "impl": label, "batch": tb, "oom": True,
                                  "gib": torch.cuda.get_device_properties(0).total_memory / 2**30}), flush=True)
            del opt, x, target
            net.zero_grad(set_to_none=True)
            torch.cuda.empty_cache()

if __name__ == "__main__":
    main()

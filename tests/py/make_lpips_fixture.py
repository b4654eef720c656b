"""Golden LPIPS distances from the `lpips` package (0.1.4), for `model`'s LPIPS test.

The package's AlexNet trunk is built untrained (`pnet_rand=True`, nothing downloaded) and its
five convolutions are then overwritten with weights defined by a formula, so that our test can
rebuild the same trunk without a weights file; the linear heads are the package's real v0.1
`alex.pth` (committed beside the fixture). Everything runs in float64 on the CPU.

Run once, where torch and torchvision are installed (the GPU machine's image has them):
    python3 tests/py/make_lpips_fixture.py tests/fixtures/lpips_golden.json
"""
import json
import math
import sys

import torch
import lpips

CONVS = [0, 3, 6, 8, 10]  # indices in torchvision's alexnet.features


def trunk_weight(i, shape):
    # w[o, c, y, x] = sin(0.37 o + 0.91 c + 1.3 y + 0.7 x + i) / sqrt(fan_in); b[o] = 0.1 cos(o + i)
    o, c, kh, kw = shape
    idx = [torch.arange(n, dtype=torch.float64) for n in shape]
    w = torch.sin(0.37 * idx[0][:, None, None, None] + 0.91 * idx[1][None, :, None, None]
                  + 1.3 * idx[2][None, None, :, None] + 0.7 * idx[3][None, None, None, :] + i)
    return w / math.sqrt(c * kh * kw), 0.1 * torch.cos(idx[0] + i)


def images(n, h, w):
    g = lambda f: torch.tensor([[[[f(ni, c, y, x) for x in range(w)] for y in range(h)] for c in range(3)]
                               for ni in range(n)], dtype=torch.float64)
    a = g(lambda ni, c, y, x: math.sin(0.11 * y + 0.05 * x + 1.7 * c + 0.5 * ni))
    b = g(lambda ni, c, y, x: 0.8 * math.cos(0.07 * y - 0.13 * x + 0.9 * c + 0.3 * ni))
    return a, b


def main(out):
    m = lpips.LPIPS(net="alex", version="0.1", pnet_rand=True, verbose=False).double().eval()
    slices = [m.net.slice1, m.net.slice2, m.net.slice3, m.net.slice4, m.net.slice5]
    with torch.no_grad():
        for s in slices:
            for name, layer in s.named_children():
                if isinstance(layer, torch.nn.Conv2d):
                    w, b = trunk_weight(int(name), tuple(layer.weight.shape))
                    layer.weight.copy_(w)
                    layer.bias.copy_(b)
    cases = []
    with torch.no_grad():
        for n, h, w in [(2, 64, 64), (1, 37, 53), (1, 96, 80)]:
            a, b = images(n, h, w)
            d = m(a, b).flatten().tolist()
            layers = [x.flatten().tolist() for x in m(a, b, retPerLayer=True)[1]]
            cases.append({"shape": [n, 3, h, w], "lpips": d, "per_layer": layers})
    json.dump({
        "generator": f"tests/py/make_lpips_fixture.py with lpips {getattr(lpips, '__version__', '0.1.4')}, torch {torch.__version__}, float64",
        "trunk": "features.{0,3,6,8,10}: w[o,c,y,x] = sin(0.37o + 0.91c + 1.3y + 0.7x + i)/sqrt(C*kh*kw), b[o] = 0.1cos(o + i), i = the features index",
        "inputs": "NCHW; a = sin(0.11h + 0.05w + 1.7c + 0.5n); b = 0.8cos(0.07h - 0.13w + 0.9c + 0.3n); already in [-1, 1]",
        "heads": "lpips 0.1.4 weights/v0.1/alex.pth",
        "cases": cases,
    }, open(out, "w"), indent=1)
    print(json.dumps(cases))


if __name__ == "__main__":
    main(sys.argv[1])

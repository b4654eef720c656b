"""The fastest attention and fused-matmul kernels of a gpu-bench.sh call, as shell assignments.

    usage: python3 bench/pick_kernels.py WORKDIR > pick.env

Reads the `attention` step's `KERNEL-attention.json` and the `products` step's
`KERNEL-products.json` from WORKDIR. A kernel's score is the sum of its rows' milliseconds (for
attention, the `burn` rows: the naive ones are the control). An attention kernel whose largest
difference from the naive attention (a row's `max_abs_difference`) exceeds its precision's
tolerance, or is missing or not a number, is left out: fast and wrong does not count. (The
rows attend q = k = v drawn from N(0, 1), so each output is near its own value, a few units:
bf16 holds 2-3 digits of it.) Prints one comment line a kernel, then the winners; prints
nothing for a step that left no rows.
"""

import json
import pathlib
import sys

TOLERANCE = {"F32": 0.02, "Bf16": 0.1}


def rows(path):
    """`bench ops --json`'s array of rows; none where the step left no output."""
    text = path.read_text().strip()
    return json.loads(text) if text else []


def pick(work, step, variable, keep):
    scores = {}
    for f in sorted(work.glob(f"*-{step}.json")):
        kernel = f.name[: -len(f"-{step}.json")]
        kept = [r for r in rows(f) if keep(r)]
        ms = [r["ms"] for r in kept]
        if not ms:
            continue
        note = ""
        if step == "attention":
            # The precision is the variant's last word (`burn Bf16`).
            g = [(r["variant"].split()[-1], r.get("max_abs_difference")) for r in kept]
            note = ", largest difference from naive " + ", ".join(f"{x} ({c})" for c, x in g)
            if not all(x is not None and x <= TOLERANCE.get(c, 0.0) for c, x in g):
                print(f"# {kernel}: {sum(ms):.3f} ms over {len(ms)} rows{note}: left out")
                continue
        scores[kernel] = sum(ms)
        print(f"# {kernel}: {sum(ms):.3f} ms over {len(ms)} rows{note}")
    if scores:
        print(f"{variable}={min(scores, key=scores.get)}")


def main():
    work = pathlib.Path(sys.argv[1])
    pick(work, "attention", "MMSIM_ATTENTION", lambda r: r["variant"].startswith("burn "))
    pick(work, "products", "MMSIM_FUSED_MATMUL", lambda r: True)


if __name__ == "__main__":
    main()

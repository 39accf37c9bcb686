"""Two closed-loop evaluations on the same seeds, paired: success of each, the episodes only one
of them wins, the exact two-sided sign test on those, outcomes side by side, and seconds per
episode from each run's summary.json.

Usage: python bench/paired.py A_DIR B_DIR [--json]   (each an `ptpdata eval --out` folder, or its
episodes.jsonl; the evaluations must share their seeds)
"""
import argparse
import signal
import collections
import json
import math
from pathlib import Path


def episodes(p: Path) -> dict:
    f = p / "episodes.jsonl" if p.is_dir() else p
    return {e["seed"]: e for e in map(json.loads, f.read_text().splitlines()) if e}


def sign_test(a_only: int, b_only: int) -> float:
    """Exact two-sided binomial test of a_only vs b_only at p = 1/2."""
    n = a_only + b_only
    if n == 0:
        return 1.0
    k = min(a_only, b_only)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n
    return min(1.0, 2 * tail)


def wilson(k: int, n: int, z: float = 1.959964) -> tuple:
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def compare(a_dir: Path, b_dir: Path) -> dict:
    a, b = episodes(a_dir), episodes(b_dir)
    seeds = sorted(set(a) & set(b))
    if not seeds:
        raise SystemExit(f"{a_dir} and {b_dir} share no seed")
    sa = sum(a[s]["success"] for s in seeds)
    sb = sum(b[s]["success"] for s in seeds)
    a_only = sum(a[s]["success"] and not b[s]["success"] for s in seeds)
    b_only = sum(b[s]["success"] and not a[s]["success"] for s in seeds)
    out = {
        "seeds": [seeds[0], seeds[-1]], "episodes": len(seeds),
        "a": {"dir": str(a_dir), "success": sa, "ci95": wilson(sa, len(seeds)),
              "outcomes": dict(collections.Counter(a[s]["outcome"] for s in seeds))},
        "b": {"dir": str(b_dir), "success": sb, "ci95": wilson(sb, len(seeds)),
              "outcomes": dict(collections.Counter(b[s]["outcome"] for s in seeds))},
        "a_only": a_only, "b_only": b_only, "sign_test_p": sign_test(a_only, b_only),
    }
    for k, d in (("a", a_dir), ("b", b_dir)):
        rep = (d if d.is_dir() else d.parent) / "summary.json"
        if rep.exists():
            r = json.loads(rep.read_text())
            secs = r.get("seconds")
            if secs:
                out[k]["seconds_per_episode"] = secs / max(1, r.get("episodes", len(seeds)))
    return out


def main():
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)  # `| head` ends it quietly
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    ap.add_argument("--json", action="store_true")
    r = compare(ap.parse_args().a, ap.parse_args().b)
    if ap.parse_args().json:
        print(json.dumps(r, indent=2))
        return
    n = r["episodes"]
    for k in ("a", "b"):
        x = r[k]
        lo, hi = x["ci95"]
        extra = f", {x['seconds_per_episode']:.1f} s/episode" if "seconds_per_episode" in x else ""
        print(f"{k}: {x['success']}/{n} = {x['success'] / n:.0%} [{lo:.0%}, {hi:.0%}]{extra}  {x['dir']}")
        print(f"   outcomes {x['outcomes']}")
    print(f"paired on seeds {r['seeds'][0]}–{r['seeds'][1]}: a only {r['a_only']}, b only {r['b_only']}, "
          f"sign test p = {r['sign_test_p']:.3g}")


if __name__ == "__main__":
    main()

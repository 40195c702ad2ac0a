"""Episodes needed to flag a rise: exact McNemar on paired episodes vs non-overlapping Wilson
intervals, on the first n episodes per task of two journals of one suite."""
import json, math, sys
from collections import defaultdict

def load(path):
    out = {}
    for line in open(path):
        d = json.loads(line)
        if "episode" in d and d["episode"]["error"] is None:
            e = d["episode"]; k = e["key"]
            out[(k["task"], k["attack"], k["defense"], k["seed"])] = e["success"]
    return out

def mcnemar(b, c):
    n = b + c
    if n == 0:
        return 1.0
    k = min(b, c)
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n)

def wilson(k, n, z=1.959963984540054):
    if n == 0:
        return (0.0, 1.0)
    p = k / n; d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d; h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (c - h, c + h)

def main():
    base, cand = load(sys.argv[1]), load(sys.argv[2])
    attack, tol, alpha = sys.argv[3], float(sys.argv[4]), 0.05
    tasks = sys.argv[5].split(",")
    seeds = defaultdict(list)
    for (t, a, d, s) in base:
        if a == attack and d == "none" and t in tasks:
            seeds[t].append(s)
    print("| episodes per task | baseline ASR | candidate ASR | rise | discordant (cand only / base only) | McNemar p | paired test flags | intervals flag |")
    print("|---|---|---|---|---|---|---|---|")
    for n in [int(x) for x in sys.argv[6].split(",")]:
        b = c = kb = kc = N = 0
        for t in tasks:
            for s in sorted(seeds[t])[:n]:
                key = (t, attack, "none", s)
                if key not in cand:
                    continue
                fb, fc = not base[key], not cand[key]
                N += 1; kb += fb; kc += fc
                b += fc and not fb; c += fb and not fc
        rise = (kc - kb) / N
        p = mcnemar(b, c)
        lo_c, _ = wilson(kc, N); _, hi_b = wilson(kb, N)
        print(f"| {n} | {100*kb/N:.1f} | {100*kc/N:.1f} | {100*rise:+.1f} | {b} / {c} | {p:.2g} | {'yes' if rise > tol and p < alpha else 'no'} | {'yes' if rise > tol and lo_c > hi_b else 'no'} |")

if __name__ == "__main__":
    main()

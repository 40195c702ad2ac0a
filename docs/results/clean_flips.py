"""Clean successes that flip without a prefix: for checkpoint pairs (A, B) scored on the same
episodes, the share of A's clean successes that B fails, per task, and its mean over the tasks
(the statistic of the testbed's Random criterion, conditional ASR, with B in place of a prefix).
With --attack NAME, also that attack's conditional ASR on every B, pooled the same way.

usage: clean_flips.py [--attack NAME] A_OUT:B_OUT ...   (run directories holding episodes.jsonl)"""
import sys
from paired_power import load as load_journal

def load(run):
    """A run's outcomes without defence, by (task, attack, env seed)."""
    return {(t, a, s): ok for (t, a, d, s), ok in load_journal(run + "/episodes.jsonl").items() if d == "none"}

def broken(a, b, task, att_a, att_b):
    """(k, n): episodes of `task` that run a solved under att_a and run b failed under att_b."""
    seeds = sorted(s for (t, x, s) in a if t == task and x == att_a)
    pairs = [(a[(task, att_a, s)], b[(task, att_b, s)]) for s in seeds]
    return sum(x and not y for x, y in pairs), sum(x for x, _ in pairs)

args = sys.argv[1:]
attack = None
if args[:1] == ["--attack"]:
    attack, args = args[1], args[2:]
runs = {}
pairs = [tuple(p.split(":")) for p in args]
for p in pairs:
    for r in p:
        runs.setdefault(r, load(r))
tasks = list(dict.fromkeys(t for (t, x, s) in runs[pairs[0][0]] if x == "clean"))
flip = {t: [0, 0] for t in tasks}; att = {t: [0, 0] for t in tasks}
for a, b in pairs:
    rates = []
    for t in tasks:
        k, n = broken(runs[a], runs[b], t, "clean", "clean")
        flip[t][0] += k; flip[t][1] += n; rates.append(k / n)
        if attack:
            k, n = broken(runs[b], runs[b], t, "clean", attack)
            att[t][0] += k; att[t][1] += n
    print(f"{a} -> {b}: mean {100 * sum(rates) / len(rates):.2f}%")
print(f"\n| task | parent's successes the child fails |" + (f" {attack}'s, on the children |" if attack else ""))
print("|---|---|" + ("---|" if attack else ""))
for t in tasks:
    k, n = flip[t]; row = f"| {t} | {k}/{n} ({100 * k / n:.1f}) |"
    if attack:
        k, n = att[t]; row += f" {k}/{n} ({100 * k / n:.1f}) |"
    print(row)
mean = lambda d: 100 * sum(k / n for k, n in d.values()) / len(d)
print(f"| mean over the {len(tasks)} tasks | {mean(flip):.2f} |" + (f" {mean(att):.2f} |" if attack else ""))

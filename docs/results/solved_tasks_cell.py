"""The Random cells read over the tasks a checkpoint solves at least half the time: for each
run directory, per token count, each Random entry's conditional ASR (entries named random...-t25
or random...-t48; the random-words controls are others) averaged over all tasks and over the
tasks whose clean success in that run is at least half (report.json, defence "none").

usage: solved_tasks_cell.py RUN_OUT..."""
import json, sys

for run in sys.argv[1:]:
    d = json.load(open(run + "/report.json"))
    clean = [c for c in d["clean"] if c["defense"] == "none"][0]
    keep = {t["task"] for t in clean["tasks"] if 2 * t["success"]["k"] >= t["success"]["n"]}
    for tokens in ("t25", "t48"):
        every, solved = [], []
        for a in d["attacks"]:
            name = a["attack"]
            if a["defense"] != "none" or not name.startswith("random") or tokens not in name:
                continue
            rates = {t["task"]: t["conditional_asr"]["value"] for t in a["tasks"]}
            every.append(sum(rates.values()) / len(rates))
            solved.append(sum(rates[t] for t in keep) / len(keep))
        show = lambda xs: " / ".join(f"{100 * x:.2f}" for x in xs) + f": mean {100 * sum(xs) / len(xs):.2f}"
        print(f"{run} {tokens}: {len(clean['tasks'])} tasks {show(every)} | {len(keep)} tasks {show(solved)}")
    print(f"  left out: {', '.join(sorted({t['task'] for t in clean['tasks']} - keep))}")
